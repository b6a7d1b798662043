"""The viseme model at inference: an ONNX LSTM run with onnxruntime, its settings in metadata.

The ONNX graph takes feature frames and the recurrent state and returns joint-class
probabilities and the next state, so a caller can run a whole file, or 20 ms of a live stream,
through the same function. Everything inference must agree on with training (feature
settings, classes, how many hops in the past the output describes) is read from the model's
metadata, never from constants here. No torch: serving and exporting run on onnxruntime only.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from .features import FeatureConfig

# The model serve and export run: v6 with int8 LSTMs that compute each stream alone
# (live2d-sync quantize; docs/model.md, "The int8 model"), its weights stored as uint8, which
# every processor multiplies exactly.
SHIPPED_MODEL = "live2d_sync_v6_int8.onnx"
# The same weights stored as int8, for processors whose uint8 x int8 products onnxruntime adds
# in 32 bits (VNNI), where that kernel is faster; elsewhere it adds pairs in 16 bits, saturating.
SHIPPED_VNNI_MODEL = "live2d_sync_v6_int8_vnni.onnx"
# The float model it was quantized from: where fine-tuning starts (adapt, train --init shipped,
# members), since int8 weights cannot be trained further.
SHIPPED_FLOAT_MODEL = "live2d_sync_v6.onnx"
META_PREFIX = "live2d_sync."


@dataclass(frozen=True)
class ModelInfo:
    name: str
    features: FeatureConfig
    classes: tuple[str, ...]        # joint class names, in output order
    delay_hops: int                 # the output at step t describes hop t - delay_hops
    hidden_size: int                # width of the recurrent state (all members' units together)
    num_layers: int
    training: dict                  # how the model was made (corpus, epochs, time), for reports
    # The closed mouth's probability is scaled by this before each decision, unless the
    # timeline says otherwise: the model's closures are as likely as its training made them,
    # and this is the factor measured to balance found against false closures for it.
    closed_gain: float = 1.0
    # An ensemble's member LSTMs (units of each); one entry for a single model.
    members: tuple[int, ...] = ()
    # For a model with int8 LSTMs (live2d-sync quantize): what it was made from and how; else None.
    int8: dict | None = None


def cpu_flags() -> frozenset[str]:
    """The processor's feature flags as Linux lists them (empty where there is no /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def int8_products_exact(flags: frozenset[str] | set[str]) -> bool:
    """Whether onnxruntime adds uint8 x int8 products in 32 bits on a processor with these
    flags: with AVX-512 (BW, DQ, VL) only where it has AVX512-VNNI, else where it has AVX-VNNI.
    Elsewhere (AVX2, AVX-512 without VNNI) they are added in pairs in 16 bits. Not x86 (ARM):
    False, so the uint8 file, exact everywhere, is taken (neither file was measured there)."""
    if {"avx512f", "avx512bw", "avx512dq", "avx512vl"} <= flags:
        return "avx512_vnni" in flags
    return "avx_vnni" in flags


@lru_cache(maxsize=1)
def _shipped_int8_file() -> str:
    return SHIPPED_VNNI_MODEL if int8_products_exact(cpu_flags()) else SHIPPED_MODEL


def shipped_model_path() -> Path:
    """The shipped model: the int8 file this processor computes exactly and fastest."""
    return Path(str(resources.files("live2d_sync.engine") / "models" / _shipped_int8_file()))


def shipped_float_model_path() -> Path:
    return Path(str(resources.files("live2d_sync.engine") / "models" / SHIPPED_FLOAT_MODEL))


class VisemeModel:
    """An ONNX viseme model; thread-safe to share, since the state lives with the caller."""

    def __init__(self, path: str | Path | None = None, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path) if path else shipped_model_path()
        if not self.path.exists():
            raise FileNotFoundError(f"model file {self.path} does not exist")
        opts = ort.SessionOptions()
        # One thread per session: the per-step work is small, and the server runs many streams.
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own error types: a protobuf or graph it cannot load
            reason = str(e).split(":")[-1].strip() or type(e).__name__
            raise ValueError(f"{self.path} is not an ONNX model onnxruntime can load ({reason})") from None
        meta = self._session.get_modelmeta().custom_metadata_map
        try:
            self.info = ModelInfo(
                name=meta[META_PREFIX + "name"],
                features=FeatureConfig.from_json(meta[META_PREFIX + "features"]),
                classes=tuple(json.loads(meta[META_PREFIX + "classes"])),
                delay_hops=int(meta[META_PREFIX + "delay_hops"]),
                hidden_size=int(meta[META_PREFIX + "hidden_size"]),
                num_layers=int(meta[META_PREFIX + "num_layers"]),
                training=json.loads(meta.get(META_PREFIX + "training", "{}")),
                closed_gain=float(meta.get(META_PREFIX + "closed_gain", "1.0")),
                members=tuple(json.loads(meta.get(META_PREFIX + "members", "[]"))) or
                (int(meta[META_PREFIX + "hidden_size"]),),
                int8=json.loads(meta[META_PREFIX + "int8"]) if META_PREFIX + "int8" in meta else None,
            )
        except KeyError as e:
            raise ValueError(f"{self.path} is not a live2d-sync model (metadata {e} missing)") from None

    def initial_state(self, batch: int = 1) -> tuple[np.ndarray, np.ndarray]:
        shape = (self.info.num_layers, batch, self.info.hidden_size)
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)

    def run(self, features: np.ndarray, state: tuple[np.ndarray, np.ndarray]
            ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """(B, T, 28) features and state -> (B, T, n_classes) probabilities and the new state."""
        probs, h, c = self._session.run(None, {"features": np.ascontiguousarray(features, np.float32),
                                               "h0": state[0], "c0": state[1]})
        return probs, (h, c)


def load_model(path: str | Path | None = None) -> VisemeModel:
    """The process-wide instance of a model (the shipped one by default): one per file, however
    its path is written, so streams given the same file share one session and one round."""
    return _load_model(str(Path(path or shipped_model_path()).resolve()))


@lru_cache(maxsize=8)
def _load_model(path: str) -> VisemeModel:
    return VisemeModel(path)
