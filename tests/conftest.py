import os
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

DATA = Path(__file__).parent / "data"
REAL = DATA / "real"


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """A few real recordings with phone alignments, in the corpus layout (licences: manifest)."""
    return REAL


@pytest.fixture(scope="session")
def speech_wav() -> Path:
    return REAL / "LJ001-0002.wav"


@pytest.fixture(scope="session")
def speech_16k(speech_wav):
    from live2d_sync.engine.audio import load_audio

    return load_audio(speech_wav)
