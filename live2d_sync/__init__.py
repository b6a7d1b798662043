"""live2d-sync: real-time lip sync for 2D characters (audio in, mouth shapes out).

The parts, each a subpackage whose imports point only down:

- :mod:`live2d_sync.engine`: audio in, mouth shapes out (features, the ONNX model, timeline
  passes, the streaming object, the track formats); imports nothing else of the project.
- :mod:`live2d_sync.characters`: character folders, the compositor, PSD import, plots.
- :mod:`live2d_sync.training`: synthesizers, corpora, augmentation, alignment, training, eval.
- :mod:`live2d_sync.cli`: the ``live2d-sync`` command on top; the ``server`` package beside it.

``LipSync``, ``track_file`` and ``Track`` are importable from here; they load on first use so
that ``import live2d_sync`` stays cheap (the CLI sets thread counts before numpy loads).
"""

__version__ = "0.1.0"

__all__ = ["LipSync", "Track", "track_file", "__version__"]


def __getattr__(name: str):
    if name in ("LipSync", "Track", "track_file"):
        from .engine import lipsync

        return getattr(lipsync, name)
    raise AttributeError(f"module 'live2d_sync' has no attribute {name!r}")
