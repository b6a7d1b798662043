"""Making and measuring models: synthesizers with exact phone timings (:mod:`.synth`), corpora
(:mod:`.corpus`), augmentation and revoicing (:mod:`.augment`), DTW label transfer and closure
snapping (:mod:`.align`), training and export to ONNX (:mod:`.train`), and scoring
(:mod:`.evaluate`). Training itself needs the ``train`` extra (torch)."""
