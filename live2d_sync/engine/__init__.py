"""The engine: audio in, mouth shapes out, streaming or from a file.

Stages, one module each: :mod:`.audio` (decode, resample), :mod:`.features` (MFCC + log-energy
+ deltas at 100 Hz), :mod:`.model` (the causal LSTMs in ONNX), :mod:`.timeline` (the passes
that turn per-hop probabilities into held, filtered shapes), :mod:`.visemes` (the 12 canonical
shapes and the other mouth sets), :mod:`.lipsync` (the streaming object and ``track_file``),
:mod:`.formats` (one writer per track format) and :mod:`.batch` (folders of files).
It imports nothing from training, characters or the server.
"""
