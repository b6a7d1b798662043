"""The live2d-sync service: mic in, mouth out, over websockets (see docs/protocol.md)."""
__version__ = "0.1.0"
