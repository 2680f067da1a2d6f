"""The serial pose link: protocol codec, streamer, C99 decoder."""
