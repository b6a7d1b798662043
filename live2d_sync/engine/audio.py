"""Audio in: decoding any common file or byte string to mono float32, and streaming resampling.

Everything downstream works at the model's rate (16 kHz). Resampling goes through
:class:`Resampler`, a streaming soxr resampler whose output does not depend on how the input
is chunked, so a file decoded in blocks and a live stream of the same samples give the same
16 kHz signal, and so the same features and visemes.
"""
from __future__ import annotations

import atexit
import io
import struct
import warnings
import weakref
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np
import soundfile as sf
import soxr

MODEL_SAMPLE_RATE = 16000
MIN_SAMPLE_RATE = 8000
MAX_SAMPLE_RATE = 192000
# Decode in blocks of this many seconds so hours-long files never sit in memory whole.
DECODE_BLOCK_S = 10
# Peak below this (about -80 dBFS) is digital silence: there is no voice to follow.
SILENT_PEAK = 1e-4


class AudioError(ValueError):
    """Audio that cannot be used; the message names the file and the problem."""


class AudioWarning(UserWarning):
    """Audio used as it is, with something its user should know (a truncated file); the
    message names the file. Issued with :func:`warnings.warn`."""


def check_sample_rate(sample_rate: int) -> int:
    if not isinstance(sample_rate, (int, np.integer)) or isinstance(sample_rate, bool):
        raise AudioError(f"sample rate must be an integer number of Hz, got {sample_rate!r}")
    if not MIN_SAMPLE_RATE <= sample_rate <= MAX_SAMPLE_RATE:
        raise AudioError(f"sample rate {sample_rate} Hz is not supported "
                         f"({MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE} Hz)")
    return int(sample_rate)


# soxr's low-quality setting still filters alias-free up to 91% of the output band (7.3 kHz,
# where the mel filters end at 7.6 kHz) and holds back 6 ms at 48 kHz against 21 ms for HQ:
# in a live stream every held-back millisecond is latency.
RESAMPLE_QUALITY = "LQ"


@lru_cache(maxsize=64)
def resampler_delay_ms(in_rate: int, out_rate: int = MODEL_SAMPLE_RATE) -> float:
    """Audio a streaming resampler holds back (output it owes for input already given), in ms."""
    if in_rate == out_rate:
        return 0.0
    r = soxr.ResampleStream(in_rate, out_rate, 1, dtype="float32", quality=RESAMPLE_QUALITY)
    n_in = in_rate  # one second: long past the filter's start-up
    produced = len(r.resample_chunk(np.zeros(n_in, np.float32)))
    return round((n_in * out_rate / in_rate - produced) * 1000.0 / out_rate, 3)


class Resampler:
    """Streaming resampler to ``out_rate``; chunking of the input does not change the output."""

    def __init__(self, in_rate: int, out_rate: int = MODEL_SAMPLE_RATE):
        self.in_rate = check_sample_rate(in_rate)
        self.out_rate = out_rate
        self.delay_ms = resampler_delay_ms(self.in_rate, out_rate)
        self._released = False
        self.reset()
        if self._stream is not None:
            _open_resamplers.add(self)

    def reset(self) -> None:
        if self._released:
            raise RuntimeError("resampler was released (release(), or the interpreter's exit)")
        self._stream = (None if self.in_rate == self.out_rate else
                        soxr.ResampleStream(self.in_rate, self.out_rate, 1, dtype="float32",
                                            quality=RESAMPLE_QUALITY))

    def release(self) -> None:
        """Free the soxr resampler now; the object cannot be used after."""
        self._released = True
        self._stream = None

    def push(self, samples: np.ndarray, last: bool = False) -> np.ndarray:
        """(n,) float32 at ``in_rate`` -> (m,) float32 at ``out_rate``."""
        samples = np.ascontiguousarray(samples, dtype=np.float32)
        if self._stream is None:
            if self._released:
                raise RuntimeError("resampler was released (release(), or the interpreter's exit)")
            return samples
        return self._stream.resample_chunk(samples, last=last)


# soxr's resamplers are nanobind objects. One still alive when the interpreter ends (held by a
# daemon thread's frame, a module-level cache, or a cycle that outlives the last collection)
# makes nanobind report it, and its type and every method (``process_float32``, ``clear``,
# ...), as leaked. So every open one is released at exit, before the interpreter tears down.
_open_resamplers: "weakref.WeakSet[Resampler]" = weakref.WeakSet()


@atexit.register
def _release_resamplers() -> None:
    for r in list(_open_resamplers):
        r.release()
    _open_resamplers.clear()


# 16-bit PCM is read as int16 and scaled by this (files here, live audio in server/protocol.py):
# libsndfile converts to float sample by sample,
# far slower than numpy, and the value is the same either way (sample / 32768, exact in float32).
PCM16_TO_FLOAT = np.float32(1.0 / 32768.0)


def to_mono(block: np.ndarray) -> np.ndarray:
    """(n,) or (n, channels) -> (n,) float32, channels averaged."""
    block = np.asarray(block, dtype=np.float32)
    if block.ndim == 1:
        return block
    if block.shape[1] == 1:
        return block[:, 0]  # the mean of one channel is that channel, bit for bit
    return block.mean(axis=1, dtype=np.float32)


# More channels than this in the second axis means the array is (channels, n), not (n, channels).
_MAX_CHANNELS = 16


def as_samples(samples) -> np.ndarray:
    """Audio as callers hold it -> (n,) float32 for the pipeline.

    Takes (n,) or (n, channels), as soundfile and sounddevice give it (channels are averaged),
    floats in [-1, 1] or signed integer PCM (scaled by its full range). Refuses what would
    otherwise run silently wrong: (channels, n), NaN or infinite samples, unsigned integers.
    """
    x = np.asarray(samples)
    if x.ndim == 1 and x.dtype == np.float32:  # what the server and a live stream pass: checked only
        if not np.isfinite(x).all():
            raise AudioError("samples contain NaN or infinite values")
        return x
    if x.ndim == 2 and x.shape[1] > _MAX_CHANNELS:
        raise AudioError(f"samples of shape {x.shape} look like (channels, n); pass (n,) or (n, channels)")
    if x.ndim not in (1, 2):
        raise AudioError(f"samples must be (n,) or (n, channels), not of shape {x.shape}")
    if np.issubdtype(x.dtype, np.signedinteger):
        x = x.astype(np.float32) / np.float32(-np.iinfo(x.dtype).min)
    elif not np.issubdtype(x.dtype, np.floating):
        raise AudioError(f"samples must be float or signed integer PCM, not {x.dtype}")
    elif not np.isfinite(x).all():
        raise AudioError("samples contain NaN or infinite values")
    return to_mono(x)


def _file_rate(path: Path, rate: int) -> int:
    """:func:`check_sample_rate`, with the file's name in the error."""
    try:
        return check_sample_rate(rate)
    except AudioError as e:
        raise AudioError(f"{path}: {e}") from None


def open_error(path: Path, e: Exception) -> AudioError:
    """What is wrong with a file that could not be opened as audio (``e``: the decoder's error),
    naming it."""
    if not path.exists():
        return AudioError(f"{path}: no such file")
    if path.is_dir():
        return AudioError(f"{path}: is a folder, not an audio file")
    if path.stat().st_size == 0:
        return AudioError(f"{path}: file is empty")
    # FFmpeg's errors read "[Errno 1094995529] Invalid data found when processing input: 'x.wav'";
    # the number and the repeated name tell a user nothing.
    reason = getattr(e, "strerror", None) or str(e)
    return AudioError(f"{path}: not readable audio ({reason})")


# A data size of 0 or 0xFFFFFFFF (FFmpeg), or about 2 GiB (SoX: 0x7ffff000), is a writer's
# placeholder for "length unknown" (a WAV written to a pipe), not a claim about the data.
_WAV_SIZE_UNKNOWN = 0x7FFF0000


def _wav_data_chunk(path: Path) -> tuple[int, int, int, int] | None:
    """(data size the header declares, data bytes the file holds, byte rate, block align) of a
    RIFF, RIFX or RF64 WAVE file; None for other files and for a size the writer left open."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] not in (b"RIFF", b"RIFX", b"RF64") or head[8:12] != b"WAVE":
            return None
        order = ">" if head[:4] == b"RIFX" else "<"
        byte_rate = block_align = 0
        ds64_data = None
        pos = 12
        for _ in range(64):  # the data chunk comes after a few small ones
            f.seek(pos)
            chunk = f.read(8)
            if len(chunk) < 8:
                return None
            cid, n = chunk[:4], struct.unpack(order + "I", chunk[4:])[0]
            if cid == b"ds64":
                body = f.read(16)
                if len(body) == 16:
                    ds64_data = struct.unpack("<Q", body[8:])[0]
            elif cid == b"fmt ":
                body = f.read(14)
                if len(body) == 14:
                    byte_rate, block_align = struct.unpack(order + "IH", body[8:])
            elif cid == b"data":
                if n == 0xFFFFFFFF and ds64_data is not None:
                    n = ds64_data
                elif n == 0 or n >= _WAV_SIZE_UNKNOWN:
                    return None
                return n, size - (pos + 8), byte_rate, block_align
            pos += 8 + n + (n & 1)
    return None


def _two_durations(a: float, b: float) -> tuple[str, str]:
    """Two durations in seconds, with as many decimals (2 to 6) as it takes to tell them apart."""
    d = 2
    while d < 6 and f"{a:.{d}f}" == f"{b:.{d}f}":
        d += 1
    return f"{a:.{d}f}", f"{b:.{d}f}"


def wav_truncation(path: Path, frames: int, rate: int) -> str | None:
    """The note "truncated: header says .. s, file holds .. s" for a WAV whose header declares
    more audio than the file holds (a copy cut short, or a header that claims too much), else None.
    ``frames``: what the decoder reads from it (libsndfile stops at the file's end)."""
    try:
        found = _wav_data_chunk(path)
    except (OSError, struct.error):
        return None
    if found is None:
        return None
    declared, held, byte_rate, block_align = found
    if declared - held < max(1, block_align):
        return None
    if byte_rate:
        header_s = declared / byte_rate
    elif block_align:
        header_s = declared // block_align / rate
    else:
        return None
    says, holds = _two_durations(header_s, frames / rate)
    return f"truncated: header says {says} s, file holds {holds} s"


def _finite(block: np.ndarray, path: Path) -> np.ndarray:
    if not np.isfinite(block).all():
        raise AudioError(f"{path}: contains NaN or infinite samples")
    return block


def iter_file_blocks(path: str | Path, block_s: int = DECODE_BLOCK_S) -> tuple[int, Iterator[np.ndarray]]:
    """(native rate, iterator of mono float32 blocks) for any file soundfile or FFmpeg reads.

    soundfile (libsndfile) covers WAV, FLAC, OGG and MP3; anything else goes through PyAV.
    """
    path = Path(path)
    try:
        info = sf.info(str(path))
    except Exception as e:  # libsndfile does not know it: try FFmpeg, else report libsndfile's view
        try:
            return _av_blocks(path, block_s)
        except AudioError:
            raise
        except Exception:
            raise open_error(path, e) from None
    rate = _file_rate(path, info.samplerate)
    # Only WAV headers are read here: libsndfile reads a cut-short file up to its end and says
    # nothing.
    cut = wav_truncation(path, info.frames, rate)
    if cut and not info.frames:  # nothing left to use: the truncation is the error
        raise AudioError(f"{path}: contains no audio samples ({cut})")
    if cut:
        warnings.warn(AudioWarning(f"{path}: {cut}; using what is there"), stacklevel=2)

    def gen() -> Iterator[np.ndarray]:
        try:
            with sf.SoundFile(str(path)) as f:
                pcm16 = f.subtype == "PCM_16"
                while True:
                    if pcm16:
                        block = f.read(rate * block_s, dtype="int16").astype(np.float32)
                        block *= PCM16_TO_FLOAT
                    else:
                        # Integer PCM is always finite; float files can hold NaN or infinity.
                        block = f.read(rate * block_s, dtype="float32")
                        if f.subtype in ("FLOAT", "DOUBLE"):
                            _finite(block, path)
                    if not len(block):
                        break
                    yield to_mono(block)
        except AudioError:
            raise
        except Exception as e:
            raise AudioError(f"{path}: decoding failed ({e})") from e

    return rate, gen()


def _av_blocks(path: Path, block_s: int) -> tuple[int, Iterator[np.ndarray]]:
    import av

    try:
        container = av.open(str(path))
        stream = next(s for s in container.streams if s.type == "audio")
    except StopIteration:
        raise AudioError(f"{path}: has no audio stream") from None
    except Exception as e:
        raise open_error(path, e) from None
    native = stream.codec_context.sample_rate or stream.rate
    if not native:
        # FFmpeg picks a demuxer by the extension and opens even an empty or garbled file with
        # it; a stream whose rate it could not read holds no audio it can decode.
        container.close()
        raise open_error(path, ValueError("no audio FFmpeg can decode"))
    rate = _file_rate(path, native)
    resampler = av.AudioResampler(format="flt", layout="mono", rate=rate)

    def gen() -> Iterator[np.ndarray]:
        pending: list[np.ndarray] = []
        have = 0
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    a = out.to_ndarray().reshape(-1).astype(np.float32)
                    pending.append(a)
                    have += len(a)
                    if have >= rate * block_s:
                        yield _finite(np.concatenate(pending), path)
                        pending, have = [], 0
            for out in resampler.resample(None):
                pending.append(out.to_ndarray().reshape(-1).astype(np.float32))
        except AudioError:
            raise
        except Exception as e:
            raise AudioError(f"{path}: decoding failed ({e})") from e
        finally:
            container.close()
        if pending:
            yield _finite(np.concatenate(pending), path)

    return rate, gen()


def load_audio(path: str | Path, sample_rate: int = MODEL_SAMPLE_RATE) -> np.ndarray:
    """Whole file as (n,) float32 mono at ``sample_rate``. For long files prefer blocks."""
    rate, blocks = iter_file_blocks(path)
    rs = Resampler(rate, sample_rate)
    out = [rs.push(b) for b in blocks]
    out.append(rs.push(np.zeros(0, np.float32), last=True))
    audio = np.concatenate(out) if out else np.zeros(0, np.float32)
    if not len(audio):
        raise AudioError(f"{path}: contains no audio samples")
    return audio


def decode_audio_bytes(data: bytes, sample_rate: int = MODEL_SAMPLE_RATE, name: str = "upload") -> np.ndarray:
    """Decode an in-memory audio file (any format soundfile or FFmpeg reads)."""
    if not data:
        raise AudioError(f"{name}: file is empty")
    try:
        audio, rate = sf.read(io.BytesIO(data), dtype="float32", always_2d=True)
    except Exception:
        import tempfile

        # FFmpeg needs a seekable file for some containers; a temporary file is the simple way.
        with tempfile.NamedTemporaryFile(suffix=Path(name).suffix or ".bin") as tmp:
            tmp.write(data)
            tmp.flush()
            try:
                return load_audio(tmp.name, sample_rate)
            except AudioError as e:
                raise AudioError(str(e).replace(tmp.name, name)) from None
    rs = Resampler(_file_rate(name, rate), sample_rate)
    out = np.concatenate([rs.push(to_mono(_finite(audio, name))), rs.push(np.zeros(0, np.float32), last=True)])
    if not len(out):
        raise AudioError(f"{name}: contains no audio samples")
    return out


def pcm_to_float(data: bytes, fmt: str) -> np.ndarray:
    """Little-endian ``pcm16`` or ``f32`` bytes -> (n,) float32 in [-1, 1]."""
    if fmt == "pcm16":
        if len(data) % 2:
            raise AudioError(f"pcm16 data must be a whole number of 2-byte samples, got {len(data)} bytes")
        return np.frombuffer(data, dtype="<i2").astype(np.float32) / 32768.0
    if fmt == "f32":
        if len(data) % 4:
            raise AudioError(f"f32 data must be a whole number of 4-byte samples, got {len(data)} bytes")
        x = np.frombuffer(data, dtype="<f4").astype(np.float32)
        if not np.all(np.isfinite(x)):
            raise AudioError("f32 data contains NaN or infinite samples")
        return np.clip(x, -1.0, 1.0)
    raise AudioError(f"unknown sample format {fmt!r} (use 'pcm16' or 'f32')")
