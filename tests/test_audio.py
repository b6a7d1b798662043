import numpy as np
import pytest
import soundfile as sf

from live2d_sync.engine.audio import AudioError, Resampler, decode_audio_bytes, load_audio, pcm_to_float


def tone(sr, seconds=1.0, channels=1):
    t = np.arange(int(sr * seconds)) / sr
    x = (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32)
    return np.stack([x] * channels, axis=1) if channels > 1 else x


@pytest.mark.parametrize("ext,fmt,subtype", [(".wav", "WAV", "PCM_16"), (".flac", "FLAC", "PCM_16"),
                                             (".ogg", "OGG", "VORBIS"), (".mp3", "MP3", "MPEG_LAYER_III")])
def test_common_formats_any_rate_mono_or_stereo(tmp_path, ext, fmt, subtype):
    """WAV, FLAC, OGG and MP3 at 44.1 kHz stereo decode to 16 kHz mono of the same length."""
    p = tmp_path / f"a{ext}"
    sf.write(p, tone(44100, 1.0, 2), 44100, format=fmt, subtype=subtype)
    a = load_audio(p)
    assert a.ndim == 1 and a.dtype == np.float32
    assert abs(len(a) - 16000) < 1200  # MP3 adds encoder padding
    assert 0.1 < np.abs(a).max() < 0.5


def test_errors_name_the_file_and_problem(tmp_path):
    """Missing, empty, folder and non-audio inputs each get a clear message."""
    with pytest.raises(AudioError, match="no such file"):
        load_audio(tmp_path / "nope.wav")
    # Each extension reaches its own decoder (libsndfile or FFmpeg picks a demuxer by it), and
    # each must still say what is wrong with the file rather than what a decoder made of it.
    for ext in ("wav", "flac", "ogg", "mp3", "m4a", "opus"):
        (tmp_path / f"empty.{ext}").write_bytes(b"")
        with pytest.raises(AudioError, match=rf"empty\.{ext}: file is empty"):
            load_audio(tmp_path / f"empty.{ext}")
        (tmp_path / f"notes.{ext}").write_text("these are my notes, not audio\n" * 20)
        with pytest.raises(AudioError, match=rf"notes\.{ext}: not readable audio") as e:
            load_audio(tmp_path / f"notes.{ext}")
        assert "Errno" not in str(e.value) and str(e.value).count(f"notes.{ext}") == 1
    with pytest.raises(AudioError, match="folder"):
        load_audio(tmp_path)


def test_resampler_is_chunking_invariant():
    """A 48 kHz stream resampled in pieces equals the whole resampled at once."""
    x = tone(48000, 0.5)
    whole = Resampler(48000)
    a = np.concatenate([whole.push(x), whole.push(np.zeros(0, np.float32), last=True)])
    parts = Resampler(48000)
    b = np.concatenate([parts.push(x[i:i + 777]) for i in range(0, len(x), 777)] +
                       [parts.push(np.zeros(0, np.float32), last=True)])
    assert np.array_equal(a, b)


def test_unsupported_rate(tmp_path):
    """A rate outside 8-192 kHz is refused; a file's refusal names the file."""
    with pytest.raises(AudioError, match="sample rate"):
        Resampler(4000)
    sf.write(tmp_path / "low.wav", np.zeros(4000, np.float32), 4000)
    with pytest.raises(AudioError, match=r"low\.wav: sample rate 4000 Hz is not supported"):
        load_audio(tmp_path / "low.wav")


def test_decode_bytes(tmp_path):
    import io

    buf = io.BytesIO()
    sf.write(buf, tone(22050), 22050, format="WAV")
    a = decode_audio_bytes(buf.getvalue())
    assert abs(len(a) - 16000) <= 1
    with pytest.raises(AudioError, match="upload"):
        decode_audio_bytes(b"definitely not audio" * 10)


def test_pcm_decoding():
    assert np.allclose(pcm_to_float(np.array([0, 16384, -32768], "<i2").tobytes(), "pcm16"), [0, 0.5, -1])
    with pytest.raises(AudioError, match="2-byte"):
        pcm_to_float(b"\x00\x01\x02", "pcm16")
    with pytest.raises(AudioError, match="NaN"):
        pcm_to_float(np.array([np.nan], "<f4").tobytes(), "f32")


@pytest.mark.parametrize("fmt,channels", [("WAV", 1), ("WAV", 2), ("FLAC", 1), ("AIFF", 2)])
def test_16_bit_pcm_decodes_to_libsndfiles_own_floats(tmp_path, fmt, channels):
    """16-bit files are read as integers and scaled here; the samples equal libsndfile's floats."""
    from live2d_sync.engine.audio import iter_file_blocks, to_mono

    rng = np.random.default_rng(0)
    x = rng.integers(-32768, 32768, size=(50000, channels)).astype(np.int16)
    x[:4, 0] = [-32768, 32767, 0, -1]
    p = tmp_path / f"a.{fmt.lower()}"
    sf.write(p, x, 16000, format=fmt, subtype="PCM_16")
    rate, blocks = iter_file_blocks(p, block_s=1)
    got = np.concatenate(list(blocks))
    want = to_mono(sf.read(p, dtype="float32", always_2d=True)[0])
    assert rate == 16000 and got.dtype == np.float32 and np.array_equal(got, want)


def _with_data_size(data: bytes, size: int) -> bytes:
    """A WAV's bytes with its data chunk's declared size set to ``size``."""
    import struct

    i = data.index(b"data")
    return data[:i + 4] + struct.pack("<I", size) + data[i + 8:]


def test_a_truncated_wav_warns_and_gives_what_is_there(tmp_path):
    """A WAV cut short mid-file, or one whose header claims more than the file holds, warns
    naming the file and what is missing, and decodes to the samples the file holds."""
    import warnings

    from live2d_sync.engine.audio import AudioWarning

    x = tone(16000, 2.0)
    sf.write(tmp_path / "whole.wav", x, 16000, subtype="PCM_16")
    data = (tmp_path / "whole.wav").read_bytes()
    cut = tmp_path / "speech.wav"
    cut.write_bytes(data[:len(data) * 6 // 10])
    with pytest.warns(AudioWarning) as w:
        a = load_audio(cut)
    assert [str(m.message) for m in w] == [
        f"{cut}: truncated: header says 2.00 s, file holds 1.20 s; using what is there"]
    held = sf.read(cut, dtype="float32")[0]
    sf.write(tmp_path / "part.wav", held, 16000, subtype="PCM_16")
    assert np.array_equal(a, load_audio(tmp_path / "part.wav"))

    claims = tmp_path / "claims.wav"
    claims.write_bytes(_with_data_size(data, 10 * 32000 * 2))
    with pytest.warns(AudioWarning, match=r"claims\.wav: truncated: header says 20\.00 s, file holds 2\.00 s"):
        assert np.array_equal(load_audio(claims), load_audio(tmp_path / "whole.wav"))

    # A whole file, one whose writer left the size open (a pipe: 0 or 0xFFFFFFFF), and one with
    # a chunk after the audio (more bytes than the data chunk) are not truncated.
    (tmp_path / "piped.wav").write_bytes(_with_data_size(data, 0xFFFFFFFF))
    (tmp_path / "tagged.wav").write_bytes(data + b"LIST\x04\x00\x00\x00INFO")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("whole.wav", "piped.wav", "tagged.wav"):
            assert len(load_audio(tmp_path / name)) == 32000


def test_a_wav_with_no_samples_is_an_error_naming_the_file(tmp_path):
    """A header with no samples after it is "contains no audio samples", with the truncation
    when the header says there should be some."""
    sf.write(tmp_path / "whole.wav", tone(16000, 1.0), 16000, subtype="PCM_16")
    data = (tmp_path / "whole.wav").read_bytes()
    header = data[:data.index(b"data") + 8]
    (tmp_path / "cut.wav").write_bytes(header)
    with pytest.raises(AudioError, match=r"cut\.wav: contains no audio samples \(truncated: header says "
                                         r"1\.00 s, file holds 0\.00 s\)"):
        load_audio(tmp_path / "cut.wav")
    (tmp_path / "none.wav").write_bytes(_with_data_size(header, 0))
    with pytest.raises(AudioError, match=r"none\.wav: contains no audio samples$"):
        load_audio(tmp_path / "none.wav")


def test_nan_samples_in_a_file_are_an_error_naming_it(tmp_path):
    """A float file holding NaN or infinity is refused with the file's name, read from disk or
    uploaded."""
    x = tone(16000, 1.0)
    x[5000] = np.nan
    sf.write(tmp_path / "nan.wav", x, 16000, subtype="FLOAT")
    with pytest.raises(AudioError, match=r"nan\.wav: contains NaN or infinite samples"):
        load_audio(tmp_path / "nan.wav")
    with pytest.raises(AudioError, match=r"take\.wav: contains NaN or infinite samples"):
        decode_audio_bytes((tmp_path / "nan.wav").read_bytes(), name="take.wav")


def test_resamplers_still_held_at_exit_are_released_not_leaked(tmp_path):
    """soxr's resamplers are nanobind objects: one still held at exit (by a daemon thread, a
    module-level cache or a cycle) was reported as leaked, with its type and methods
    ("process_float32", "clear"). Every one is released at exit, so the run ends cleanly."""
    import subprocess
    import sys

    sf.write(tmp_path / "a48.wav", tone(48000, 0.5), 48000)
    script = f"""
import functools, threading, time
import numpy as np
from live2d_sync import track_file
from live2d_sync.engine.audio import Resampler
from live2d_sync.engine.lipsync import LipSync

track_file({str(tmp_path / "a48.wav")!r}, check_silent=False)

def stream():
    ls = LipSync(48000)
    ls.push(np.zeros(4800, np.float32))
    time.sleep(60)

threading.Thread(target=stream, daemon=True).start()

@functools.lru_cache
def cached(rate):
    return Resampler(rate)

cached(44100).push(np.zeros(441, np.float32))
class Holder: pass
held = Holder(); held.me = held; held.r = Resampler(22050)
time.sleep(0.5)
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "leaked" not in r.stderr and "nanobind" not in r.stderr, r.stderr
