"""rcvpose-edge runtime: RGB-D frames in, object poses out (never imports torch)."""
__version__ = "0.1.0"
