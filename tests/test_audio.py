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
