"""Frame sources: recorded BOP scenes and the live OAK-D (DepthAI v3)."""
