"""live2d-sync: real-time lip sync for 2D characters (audio in, mouth shapes out)."""

__version__ = "0.1.0"
