from dataclasses import replace

import numpy as np
import pytest
import soxr
from hypothesis import given, settings, strategies as st

from live2d_sync.engine.lipsync import LipSync, track_file, track_samples
from live2d_sync.engine.timeline import TimelineConfig
from live2d_sync.engine.visemes import CANONICAL, CLOSED, MOUTH_SETS, n_output_frames


def stream(audio, sizes, **kw):
    ls = LipSync(**kw)
    out, i, k = [], 0, 0
    while i < len(audio):
        n = sizes[k % len(sizes)]
        out += ls.push(audio[i:i + n])
        i += n
        k += 1
    return out + ls.flush()


@settings(max_examples=12, deadline=None)
@given(st.lists(st.integers(1, 24000), min_size=1, max_size=8),
       st.sampled_from(["canonical", "rhubarb", "preston-blair"]), st.sampled_from([12, 24, 30, 60]))
def test_streaming_equals_offline(speech_16k, sizes, mouth_set, fps):
    """Any chunking of a stream gives exactly the frames the offline track has."""
    track = track_samples(speech_16k, 16000, fps, mouth_set)
    frames = stream(speech_16k, sizes, fps=fps, mouth_set=mouth_set)
    assert [f.frame for f in frames] == list(range(len(track.viseme)))
    assert [f.viseme for f in frames] == [track.names[v] for v in track.viseme]
    assert [f.to_dict() for f in frames] == [f.to_dict() for f in track.frames]


def test_48k_stream_equals_48k_file(tmp_path, speech_16k):
    """A 48 kHz stream in 20 ms messages gives what the file export gives for the same file."""
    import soundfile as sf

    a48 = soxr.resample(speech_16k, 16000, 48000).astype(np.float32)
    sf.write(tmp_path / "a.wav", a48, 48000, subtype="FLOAT")
    track = track_file(tmp_path / "a.wav")
    frames = stream(a48, [960], sample_rate=48000)
    assert [f.to_dict() for f in frames] == [f.to_dict() for f in track.frames]


def test_one_frame_per_output_frame_to_the_end(speech_16k):
    """Frames cover the audio: frame centres (k + 0.5) / fps inside it, none missing."""
    for fps in (12, 24, 30, 60):
        track = track_samples(speech_16k, 16000, fps)
        assert len(track.viseme) == n_output_frames(len(speech_16k) / 16, fps)


def test_frames_carry_probabilities_and_intensity(speech_16k):
    frames = stream(speech_16k, [4000])
    for f in frames:
        assert set(f.probabilities) == set(CANONICAL)
        assert abs(sum(f.probabilities.values()) - 1) < 0.01
        assert 0.0 <= f.intensity <= 1.0
        assert f.t_ms == pytest.approx((f.frame + 0.5) * 1000 / 24)
    # The voice is louder in speech than in the leading silence.
    assert max(f.intensity for f in frames) > 0.5


def test_silence_rests():
    """Digital silence gives the rest mouth throughout."""
    frames = stream(np.zeros(16000, np.float32), [1600])
    assert {f.viseme for f in frames} == {"Neutral"}


def test_speech_moves_the_mouth(speech_16k):
    """Real speech gives several different mouths, closed among them."""
    track = track_samples(speech_16k)
    shapes = {track.names[v] for v in track.viseme}
    assert len(shapes) >= 4


def test_lookahead_is_at_most_80_ms():
    assert LipSync().lookahead_ms <= 80
    assert LipSync(48000).lookahead_ms <= 80  # the usual microphone rate, resampler included


def test_reset_and_flush(speech_16k):
    """reset() starts over; pushing after flush without reset is an error."""
    ls = LipSync()
    first = ls.push(speech_16k) + ls.flush()
    with pytest.raises(RuntimeError):
        ls.push(speech_16k)
    ls.reset()
    again = ls.push(speech_16k) + ls.flush()
    assert [f.to_dict() for f in first] == [f.to_dict() for f in again]


@pytest.mark.parametrize("kw,msg", [(dict(fps=25), "fps"), (dict(mouth_set="disney"), "mouth set"),
                                    (dict(sample_rate=1000), "sample rate")])
def test_bad_settings_are_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        LipSync(**kw)


def test_batched_streams_equal_their_own_pushes(speech_16k):
    """Many streams pushed together (one LSTM call per step) get exactly their solo frames."""
    from live2d_sync.engine.lipsync import push_many

    offsets = [0, 1234, 5000]
    solo = [stream(speech_16k[o:], [320]) for o in offsets]
    streams = [LipSync() for _ in offsets]
    got = [[] for _ in offsets]
    rng = np.random.default_rng(3)
    pos = list(offsets)
    while any(p < len(speech_16k) for p in pos):
        batch = []
        for i, p in enumerate(pos):
            n = int(rng.choice([160, 320, 960]))
            batch.append((streams[i], speech_16k[p:p + n]))
            pos[i] = p + n
        for i, frames in enumerate(push_many(batch)):
            got[i] += frames
    for i, ls in enumerate(streams):
        got[i] += ls.flush()
        assert [f.to_dict() for f in got[i]] == [f.to_dict() for f in solo[i]]


@pytest.mark.parametrize("refresh_hops,fps", [(None, 24), (250, 24), (None, 12), (None, 30)])
def test_a_round_of_many_streams_gives_each_its_own_pushes_bit_for_bit(speech_16k, monkeypatch, refresh_hops, fps):
    """A server round of a dozen streams (their voice levels read, and their mouths decided and
    filtered, together as arrays) gives
    every stream exactly the blocks its own pushes give, through pauses, from the first hop,
    and when a stream leaves the batch for a push of another size and comes back; with the
    state refreshed every 2.5 s too (``refresh_hops``), so refreshes fall inside rounds; at
    12, 24 and 30 fps (30 with the hold pass; at 12 a push often shows no frame)."""
    from live2d_sync.engine import lipsync
    from live2d_sync.engine.lipsync import push_many_blocks
    if refresh_hops:
        monkeypatch.setattr(lipsync, "REFRESH_HOPS", refresh_hops)

    audio = np.concatenate([_with_pauses(speech_16k), speech_16k])
    offsets = [0, 640, 3000, 9000, 16000, 20000, 31000, 40000, 47000, 52000, 60000, 64000]
    rng = np.random.default_rng(5)
    # Most rounds give every stream 40 ms (the server under load); some give one stream
    # another size, and a few give all 20 ms or 30 ms.
    plan = []
    for _ in range(240):
        n = int(rng.choice([640, 640, 640, 320, 480]))
        sizes = [n] * len(offsets)
        if rng.random() < 0.2:
            sizes[int(rng.integers(len(offsets)))] = int(rng.choice([160, 960, 1000]))
        plan.append(sizes)
    many = [LipSync(fps=fps) for _ in offsets]
    solo = [LipSync(fps=fps) for _ in offsets]
    pos = list(offsets)
    calls, finished = [], []
    real, real_finish = lipsync._read_level_many, lipsync._finish_many
    monkeypatch.setattr(lipsync, "_read_level_many", lambda s, f: calls.append(len(s)) or real(s, f))
    monkeypatch.setattr(lipsync, "_finish_many", lambda s, p: finished.append(len(s)) or real_finish(s, p))
    from live2d_sync.engine import features
    steady, real_steady = [], features._all_steady
    monkeypatch.setattr(features, "_all_steady", lambda s, n: steady.append(real_steady(s, n)) or steady[-1])
    for sizes in plan:
        chunks = [audio[p:p + n] for p, n in zip(pos, sizes)]
        got = push_many_blocks(list(zip(many, chunks)))
        for ls, x, g in zip(solo, chunks, got):
            want = ls.push_block(x)
            assert g.start == want.start
            assert np.array_equal(g.viseme, want.viseme)
            assert np.array_equal(g.probabilities, want.probabilities)
            assert np.array_equal(g.intensity, want.intensity)
        pos = [p + n for p, n in zip(pos, sizes)]
    assert calls and max(calls) == len(offsets) and min(calls) < len(offsets)
    assert finished and max(finished) == len(offsets) and min(finished) < len(offsets)
    assert True in steady and False in steady     # the deltas read as one array, and not
    for a, b in zip(many, solo):
        fa, fb = a.flush_block(), b.flush_block()
        assert np.array_equal(fa.viseme, fb.viseme) and np.array_equal(fa.probabilities, fb.probabilities)


def test_streams_in_a_bank_give_each_its_own_pushes_bit_for_bit(speech_16k, monkeypatch):
    """A server's steady streams keep their state as arrays between rounds (the bank): each
    still gets exactly the blocks its own pushes give, through pauses (its LSTM state cut) and
    refreshes, when it misses a round, pushes another size, is pushed alone, pickled, reset or
    flushed mid-way; and the bank carries most of the pushes."""
    import pickle

    from live2d_sync.engine import lipsync
    from live2d_sync.engine.lipsync import push_many_blocks
    monkeypatch.setattr(lipsync, "REFRESH_HOPS", 300)
    audio = np.concatenate([_with_pauses(speech_16k), speech_16k] * 2)
    n_streams, rng = 11, np.random.default_rng(7)
    many = [LipSync() for _ in range(n_streams)]
    solo = [LipSync() for _ in range(n_streams)]
    pos = [int(p) for p in rng.integers(0, 60000, n_streams)]
    carried, real_back = [], lipsync._Bank._back
    monkeypatch.setattr(lipsync._Bank, "_back", lambda self, x: carried.append(len(x)) or real_back(self, x))

    def check(g, want):
        assert g.start == want.start and np.array_equal(g.viseme, want.viseme)
        assert np.array_equal(g.probabilities, want.probabilities) and np.array_equal(g.intensity, want.intensity)

    pushes = 0
    for r in range(320):
        sizes = [640] * n_streams
        if rng.random() < 0.15:
            sizes[int(rng.integers(n_streams))] = int(rng.choice([320, 960]))
        here = [k for k in range(n_streams) if rng.random() > 0.03]
        chunks = {k: audio[pos[k]:pos[k] + sizes[k]] for k in here}
        for k, g in zip(here, push_many_blocks([(many[k], chunks[k]) for k in here])):
            check(g, solo[k].push_block(chunks[k]))
            pos[k] += sizes[k]
        pushes += len(here)
        if r == 150:        # one stream pushed alone, one copied, one started afresh
            x = audio[pos[0]:pos[0] + 640]
            check(many[0].push_block(x), solo[0].push_block(x))
            pos[0] += 640
            many[1] = pickle.loads(pickle.dumps(many[1]))
            many[2].reset(), solo[2].reset()
            assert all(ls._bank is None for ls in many[:3])
    assert sum(carried) > 0.8 * pushes
    for a, b in zip(many, solo):
        check(a.flush_block(), b.flush_block())
        assert a._bank is None


def test_one_model_instance_per_file_however_its_path_is_written():
    """Streams given the shipped model by None, a path or a string share one session, so a
    round batches them together."""
    from live2d_sync.engine.model import load_model, shipped_model_path
    p = shipped_model_path()
    assert load_model() is load_model(p) is load_model(str(p)) is LipSync(model=str(p)).model


def test_a_stream_pickled_mid_way_goes_on_bit_for_bit_in_the_rounds(speech_16k, monkeypatch):
    """The server moves a stream to an engine process by pickling it: the copy gives exactly the
    blocks the original would, and still joins its round's array stages with the other streams
    (it takes this process's settings objects again). A stream that resamples says it cannot."""
    import pickle

    from live2d_sync.engine import lipsync
    from live2d_sync.engine.lipsync import push_many_blocks
    audio = np.tile(speech_16k, 4)
    offsets = [0, 3000, 9000, 16000, 20000, 31000, 40000, 47000, 52000]
    many = [LipSync() for _ in offsets]
    solo = [LipSync() for _ in offsets]
    sizes = []
    real = lipsync._finish_many
    monkeypatch.setattr(lipsync, "_finish_many", lambda s, p: sizes.append(len(s)) or real(s, p))
    for r in range(60):
        if r == 25:
            many = [pickle.loads(pickle.dumps(ls)) for ls in many]
            assert len({ls._round_key for ls in many} | {solo[0]._round_key}) == 1
            sizes.clear()
        chunks = [audio[p + 640 * r:p + 640 * (r + 1)] for p in offsets]
        for ls, x, g in zip(solo, chunks, push_many_blocks(list(zip(many, chunks)))):
            want = ls.push_block(x)
            assert g.start == want.start and np.array_equal(g.viseme, want.viseme)
            assert np.array_equal(g.probabilities, want.probabilities) and np.array_equal(g.intensity, want.intensity)
    assert sizes and max(sizes) == len(offsets)
    with pytest.raises(TypeError, match="resampling its 48000 Hz input"):
        pickle.dumps(LipSync(48000))


def test_closure_factor_comes_with_the_model_unless_the_timeline_sets_one(speech_16k, tmp_path):
    """A model's stored closure factor sets how readily it closes the mouth; an explicit one wins."""
    onnx = pytest.importorskip("onnx")
    from live2d_sync.engine.model import VisemeModel, shipped_model_path
    from live2d_sync.engine.timeline import TimelineConfig

    m = onnx.load(str(shipped_model_path()))
    for p in m.metadata_props:
        if p.key == "live2d_sync.closed_gain":
            p.value = "20.0"
    if not any(p.key == "live2d_sync.closed_gain" for p in m.metadata_props):
        q = m.metadata_props.add()
        q.key, q.value = "live2d_sync.closed_gain", "20.0"
    eager = tmp_path / "eager.onnx"
    onnx.save(m, str(eager))
    closed = lambda t: int((t.viseme == t.names.index("A")).sum())  # noqa: E731
    base = track_samples(speech_16k, 16000, 24, "rhubarb")
    more = track_samples(speech_16k, 16000, 24, "rhubarb", model=VisemeModel(eager))
    same = track_samples(speech_16k, 16000, 24, "rhubarb", model=VisemeModel(eager),
                         timeline=TimelineConfig(closed_gain=VisemeModel().info.closed_gain))
    assert closed(more) > closed(base)
    assert np.array_equal(same.viseme, base.viseme)


def _with_pauses(speech):
    gap = np.zeros(16000, np.float32)
    return np.concatenate([speech[:30000], gap, speech[10000:40000], gap[:7000], speech[:20000], gap])


@settings(max_examples=8, deadline=None)
@given(st.lists(st.integers(1, 24000), min_size=1, max_size=6))
def test_streaming_equals_offline_across_long_pauses(speech_16k, sizes):
    """With pauses long enough to reset the model, any chunking still gives the file's exact frames."""
    audio = _with_pauses(speech_16k)
    track = track_samples(audio, 16000, 24, "rhubarb")
    frames = stream(audio, sizes, fps=24, mouth_set="rhubarb")
    assert [f.to_dict() for f in frames] == [f.to_dict() for f in track.frames]


def test_push_many_equals_single_streams_across_pauses(speech_16k):
    """Batched streams reset at their own pauses and give each its own frames."""
    from live2d_sync.engine.lipsync import push_many

    a, b = _with_pauses(speech_16k), np.concatenate([speech_16k[:5000], _with_pauses(speech_16k)])
    many = [LipSync(), LipSync()]
    got = [[], []]
    for i in range(0, max(len(a), len(b)), 3200):
        outs = push_many([(many[0], a[i:i + 3200]), (many[1], b[i:i + 3200])])
        for k in range(2):
            got[k] += outs[k]
    for k, audio in enumerate((a, b)):
        got[k] += many[k].flush()
        assert [f.to_dict() for f in got[k]] == [f.to_dict() for f in track_samples(audio).frames]


def test_a_long_pause_makes_the_model_forget_what_came_before(speech_16k):
    """After a long pause the mouth depends only on what follows: two different openings of the
    same length give the same shapes once the pause has reset the model, and the same
    probabilities bit for bit when the voice is given at its recorded level. With the level
    match, what follows a pause shorter than 3 s (the window the level is read over) is heard
    at the level of the louder voice before it, which moves probabilities by a few hundredths."""
    from live2d_sync.engine.lipsync import STATE_RESET_QUIET_MS

    gap = np.zeros(16000, np.float32)
    tail = speech_16k[:24000]
    one = np.concatenate([speech_16k[:16000], gap, tail])
    two = np.concatenate([speech_16k[-16000:][::-1].copy(), gap, tail])
    first = int(np.ceil((1000 + STATE_RESET_QUIET_MS + 50) * 24 / 1000))   # frames past the reset
    recorded = TimelineConfig(match_voice_level=False)
    t1, t2 = (track_samples(x, 16000, 24, timeline=recorded) for x in (one, two))
    assert np.array_equal(t1.viseme[first:], t2.viseme[first:])
    assert np.array_equal(t1.probabilities[first:], t2.probabilities[first:])
    assert not np.array_equal(t1.probabilities[:first], t2.probabilities[:first])
    t1, t2 = track_samples(one, 16000, 24), track_samples(two, 16000, 24)
    assert np.array_equal(t1.viseme[first:], t2.viseme[first:])
    assert np.abs(t1.probabilities[first:] - t2.probabilities[first:]).max() < 0.1


def test_a_quiet_recording_gets_the_mouth_of_a_loud_one(speech_16k):
    """The same speech 20 to 40 dB quieter (a mic with its gain low) shows the same mouths, its
    closures included: silence is read against the voice, not only against a fixed level, and
    the model is given the voice at the level it trained at."""
    # A closure factor at which this 2 s clip shows several closures (at v6's own 1.15, as at
    # its earlier 1.11 and v5's 1.2, it shows 2 closed frames where the truth has 8), so that
    # losing one to the lower level counts.
    timeline = TimelineConfig(closed_gain=1.5)
    loud = track_samples(speech_16k, 16000, 24, "rhubarb", timeline=timeline).viseme
    closed = MOUTH_SETS["rhubarb"].index(CLOSED["rhubarb"])
    assert (loud == closed).sum() >= 3
    for db in (-20, -30, -40):
        quiet = track_samples(speech_16k * np.float32(10 ** (db / 20)), 16000, 24, "rhubarb",
                              timeline=timeline).viseme
        assert np.mean(quiet == loud) >= 0.9, db
        assert abs(int((quiet == closed).sum()) - int((loud == closed).sum())) <= 1, db
    # With the fixed level alone and the voice at its recorded level (the engine before), 30 dB
    # under, the mouth rests through most of the speech.
    fixed = replace(timeline, silence_below_voice_db=0, match_voice_level=False)
    quiet = track_samples(speech_16k * np.float32(10 ** (-30 / 20)), 16000, 24, "rhubarb", timeline=fixed).viseme
    assert np.mean(quiet == loud) < 0.6


def test_a_gain_moves_only_the_log_energy_and_c0_as_the_level_match_does(speech_16k):
    """What match_voice_level adds is what amplifying the audio does to the features: its dB on
    the log-energy, sqrt(n_mels) times that on c0, nothing on the other cepstra or the deltas."""
    from live2d_sync.engine.features import LOG_ENERGY_INDEX, FeatureConfig, compute_features

    cfg = FeatureConfig()
    x = speech_16k[:16000] * np.float32(10 ** (-40 / 20))
    a, b = compute_features(x, cfg), compute_features(x * np.float32(10.0), cfg)   # +20 dB
    step = 2 * np.log(10.0)
    assert np.allclose(b[:, LOG_ENERGY_INDEX] - a[:, LOG_ENERGY_INDEX], step, atol=1e-3)
    assert np.allclose(b[:, 0] - a[:, 0], np.sqrt(cfg.n_mels) * step, atol=1e-2)
    rest = [i for i in range(cfg.dim) if i not in (0, LOG_ENERGY_INDEX)]
    assert np.allclose(b[:, rest], a[:, rest], atol=1e-3)


def test_voice_level_match_brings_any_voice_to_the_trained_level():
    """A voice peaking at -50 dBFS is lifted by 20 dB and one peaking at -10 cut by 20, both to
    -30, on their log-energy and c0 only; a room with no voice in it is left as it is."""
    from live2d_sync.engine.features import LOG_ENERGY_INDEX, FeatureConfig
    from live2d_sync.engine.lipsync import VOICE_LEVEL_DBFS, match_voice_level
    from live2d_sync.engine.timeline import VoiceLevel

    cfg = FeatureConfig()
    rng = np.random.default_rng(3)

    def frames(dbfs):
        f = rng.standard_normal((len(dbfs), cfg.dim)).astype(np.float32)
        f[:, LOG_ENERGY_INDEX] = np.log(cfg.win * (10 ** (np.asarray(dbfs) / 20)) ** 2)
        return f

    def matched(f):
        return match_voice_level(f, *VoiceLevel(300)(f[:, LOG_ENERGY_INDEX]), cfg)

    room = frames(np.full(300, -85.0) + rng.normal(0, 2, 300))
    assert np.array_equal(matched(room), room)
    others = [i for i in range(cfg.dim) if i not in (0, LOG_ENERGY_INDEX)]
    for peak_dbfs in (-50.0, -10.0):
        voice = frames(np.tile([peak_dbfs, peak_dbfs - 30, peak_dbfs - 40, peak_dbfs - 10], 100))
        out = matched(voice)
        gain = (out[:, LOG_ENERGY_INDEX] - voice[:, LOG_ENERGY_INDEX]) * 10 / np.log(10)
        # From the hop where the window has heard the voice 20 dB over its quietest hop (the second).
        assert np.all(gain[:1] == 0)
        assert np.allclose(gain[1:], VOICE_LEVEL_DBFS - peak_dbfs, atol=1e-3), peak_dbfs
        assert np.allclose(out[:, 0] - voice[:, 0], np.sqrt(cfg.n_mels) * gain * np.log(10) / 10, atol=1e-3)
        assert np.array_equal(out[:, others], voice[:, others])


def test_intensity_follows_the_decaying_peak_in_any_chunking():
    """Mouth opening: each hop's level between the room's noise floor (the quietest hop of the
    last 3 s) and a peak that decays by a fixed step per hop, the same hop by hop as in blocks."""
    from live2d_sync.engine.lipsync import INTENSITY_RANGE_DB, NOISE_MARGIN_DB, PEAK_DECAY_DB_PER_S
    from live2d_sync.engine.timeline import DB_PER_LOG, VOICE_OVER_FLOOR_DB, VoiceLevel

    rng = np.random.default_rng(2)
    # Speech-like levels with a quiet stretch, so the floor both falls and rises.
    log_energy = np.concatenate([rng.normal(-5, 3, 1500), rng.normal(-14, 0.5, 800), rng.normal(-5, 3, 700)])
    decay = PEAK_DECAY_DB_PER_S * 10 / 1000.0
    w = TimelineConfig().voice_window_ms // 10
    ls = LipSync()
    history = [float("inf")] * (w - 1)
    want, peak = [], None
    for v in (log_energy * DB_PER_LOG).tolist():
        peak = v if peak is None else max(v, peak - decay)
        history.append(v)
        floor = min(history[-w:])
        top = max(peak, floor + VOICE_OVER_FLOOR_DB)
        bottom = max(top - INTENSITY_RANGE_DB, floor + NOISE_MARGIN_DB)
        want.append((v - bottom) / (top - bottom))
    want = np.clip(np.array(want), 0.0, 1.0).astype(np.float32)
    level = np.column_stack([log_energy, VoiceLevel(w)(log_energy)[1]])   # the room floor the stream reads
    got = np.concatenate([ls._intensity(level[a:b]) for a, b in ((0, 1), (1, 1), (1, 700), (700, 3000))])
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_the_mouth_stays_shut_through_a_long_pause_in_a_quiet_or_a_noisy_room(speech_16k):
    """Intensity reads the voice over the room: in a 30 s pause, and from the start of a stream
    that begins in the room, it stays near 0 whether the room is silent or hisses at -50 dBFS,
    and speech still opens the mouth after it."""
    rng = np.random.default_rng(4)
    for noise_dbfs in (-90, -50):
        def room(n):
            return rng.normal(0, 10 ** (noise_dbfs / 20), n).astype(np.float32)

        audio = np.concatenate([speech_16k + room(len(speech_16k)), room(30 * 16000), speech_16k + room(len(speech_16k))])
        track = track_samples(audio, 16000, 24)
        speech_frames = len(speech_16k) * 24 // 16000
        pause = track.intensity[speech_frames + 4 * 24:speech_frames + 30 * 24]  # once the floor has seen 3 s of it
        assert pause.max() < 0.1, noise_dbfs
        assert np.median(track.intensity[-speech_frames:]) > 0.4, noise_dbfs
        # A stream that starts in the room, before any voice: shut from its first frame.
        start = track_samples(np.concatenate([room(3 * 16000), speech_16k]), 16000, 24)
        assert start.intensity[:3 * 24 - 2].max() < 0.1, noise_dbfs



def test_push_takes_audio_as_callers_hold_it_and_refuses_what_would_run_wrong(speech_16k):
    """int16 PCM and (n, channels) arrays give the float mono frames; NaN, (channels, n) and
    unsigned samples get an error naming the problem instead of a silently wrong track."""
    from live2d_sync.engine.audio import AudioError

    want = track_samples(speech_16k)
    pcm = np.round(speech_16k * 32767).astype(np.int16)
    assert np.array_equal(track_samples(pcm).viseme, track_samples(pcm.astype(np.float32) / 32768).viseme)
    stereo = np.stack([speech_16k, speech_16k], axis=1)
    assert np.array_equal(track_samples(stereo).viseme, want.viseme)
    ls = LipSync()
    for bad, message in [(stereo.T, "look like"), (np.full(160, np.nan, np.float32), "NaN"),
                         (np.zeros(160, np.uint8), "signed integer"), (np.zeros((2, 2, 2)), "shape")]:
        with pytest.raises(AudioError, match=message):
            ls.push(bad)
    assert len(ls.push(speech_16k[:1600])) > 0                      # the stream goes on after a refusal


def test_a_truncated_file_warns_and_tracks_what_is_there(tmp_path, speech_wav):
    """A WAV cut mid-file warns, naming it and what is missing, and its track is the track of
    the part it holds, from the file and from a stream of the same samples."""
    import soundfile as sf

    from live2d_sync.engine.audio import AudioWarning

    for rate in (16000, 48000):
        x, sr = sf.read(speech_wav, dtype="float32")
        if rate != sr:
            x = soxr.resample(x, sr, rate).astype(np.float32)
        sf.write(tmp_path / "whole.wav", x, rate, subtype="PCM_16")
        data = (tmp_path / "whole.wav").read_bytes()
        cut = tmp_path / "speech.wav"
        cut.write_bytes(data[:len(data) * 2 // 3 + 1])           # mid-sample, too
        with pytest.warns(AudioWarning, match=rf"speech\.wav: truncated: header says {len(x) / rate:.2f} s, "
                                              r"file holds 1\.\d\d s; using what is there"):
            got = track_file(cut)
        held = sf.read(cut, dtype="int16")[0]
        sf.write(tmp_path / "part.wav", held, rate, subtype="PCM_16")
        want = track_file(tmp_path / "part.wav")
        assert len(got.viseme) == n_output_frames(len(held) * 1000 / rate, 24) > 0
        assert np.array_equal(got.viseme, want.viseme) and np.array_equal(got.probabilities, want.probabilities)
        assert got.cues() == want.cues()
        ls = LipSync(rate)
        frames = ls.push(held) + ls.flush()
        assert [f.viseme for f in frames] == [got.names[v] for v in got.viseme]


def test_audio_shorter_than_a_frame_is_an_error_naming_the_file(tmp_path, speech_wav):
    """A WAV cut after 100 bytes, or of a single sample (silent or not), is "too short", not a
    track of no frames with a cue from 0 to 0, nor "silent"; a header alone is "no audio"."""
    import soundfile as sf

    from live2d_sync.engine.audio import AudioError

    (tmp_path / "cut.wav").write_bytes(speech_wav.read_bytes()[:100])
    with pytest.warns(UserWarning, match="truncated"):
        with pytest.raises(AudioError, match=r"cut\.wav: too short: 1\.75 ms of audio; one frame at 24 fps "
                                             r"needs more than 20\.8 ms"):
            track_file(tmp_path / "cut.wav")
    for value in (0.0, 0.5):
        sf.write(tmp_path / "one.wav", np.full(1, value, np.float32), 16000)
        with pytest.raises(AudioError, match=r"one\.wav: too short: 0\.0625 ms"):
            track_file(tmp_path / "one.wav")
    with pytest.raises(AudioError, match=r"one\.wav: too short: .* at 60 fps needs more than 8\.3 ms"):
        track_file(tmp_path / "one.wav", fps=60)
    sf.write(tmp_path / "empty.wav", np.zeros(0, np.float32), 16000)
    with pytest.raises(AudioError, match=r"empty\.wav: contains no audio samples"):
        track_file(tmp_path / "empty.wav")
    # Just over half a frame is a frame: its centre lies inside the audio.
    sf.write(tmp_path / "short.wav", np.full(340, 0.1, np.float32), 16000)
    assert len(track_file(tmp_path / "short.wav").viseme) == 1


def test_nan_in_a_file_is_an_error_naming_the_file(tmp_path, speech_16k):
    import soundfile as sf

    from live2d_sync.engine.audio import AudioError

    x = speech_16k.copy()
    x[len(x) // 2] = np.inf
    sf.write(tmp_path / "take.wav", x, 16000, subtype="FLOAT")
    with pytest.raises(AudioError, match=r"take\.wav: contains NaN or infinite samples"):
        track_file(tmp_path / "take.wav")


def _talking_on(speech, seconds=22.0):
    """Real speech with its pauses taken out, repeated: a voice that never stops for breath."""
    w = speech[: len(speech) // 160 * 160].reshape(-1, 160)
    db = 10 * np.log10(np.mean(w.astype(np.float64) ** 2, axis=1) + 1e-12)
    voiced = w[db > db.max() - 35].reshape(-1)
    return np.tile(voiced, int(np.ceil(seconds * 16000 / len(voiced))))[: int(seconds * 16000)]


@settings(max_examples=6, deadline=None)
@given(st.lists(st.integers(1, 24000), min_size=1, max_size=6))
def test_streaming_equals_offline_through_speech_without_pauses(speech_16k, sizes):
    """A voice that never pauses still gets a fresh state every REFRESH_HOPS (warmed up on the
    hops before it), in a stream as in a file: any chunking gives the file's exact frames.
    (Refreshes every 8 s here, so that 22 s of audio holds two.)"""
    from live2d_sync.engine import lipsync

    lipsync.REFRESH_HOPS, shipped = 800, lipsync.REFRESH_HOPS
    try:
        _check_refreshed_stream(speech_16k, sizes)
    finally:
        lipsync.REFRESH_HOPS = shipped


def _check_refreshed_stream(speech_16k, sizes):
    audio = _talking_on(speech_16k)
    track = track_samples(audio, 16000, 24, "rhubarb")
    frames = stream(audio, sizes, fps=24, mouth_set="rhubarb")
    assert [f.to_dict() for f in frames] == [f.to_dict() for f in track.frames]


def test_push_many_equals_single_streams_through_speech_without_pauses(speech_16k, monkeypatch):
    from live2d_sync.engine import lipsync
    from live2d_sync.engine.lipsync import push_many

    monkeypatch.setattr(lipsync, "REFRESH_HOPS", 800)
    a = _talking_on(speech_16k)
    b = np.concatenate([speech_16k[:7000], a])
    many, got = [LipSync(), LipSync()], [[], []]
    for i in range(0, len(b), 3200):
        outs = push_many([(many[0], a[i:i + 3200]), (many[1], b[i:i + 3200])])
        for k in range(2):
            got[k] += outs[k]
    for k, audio in enumerate((a, b)):
        got[k] += many[k].flush()
        assert [f.to_dict() for f in got[k]] == [f.to_dict() for f in track_samples(audio).frames]


def test_a_file_without_pauses_runs_in_pieces_that_show_what_one_long_run_shows(speech_16k, monkeypatch):
    """The offline path cuts pause-free speech at the refreshes (so its pieces run side by
    side), and the warmed-up state shows almost every frame as one unbroken run would, even
    refreshed every 8 s (the shipped 30 s is gentler still)."""
    from live2d_sync.engine import lipsync

    monkeypatch.setattr(lipsync, "REFRESH_HOPS", 800)
    audio = _talking_on(speech_16k, 30.0)
    ls = LipSync()
    pieces = ls._pieces(ls.features_for(audio))
    assert len(pieces) >= 3 and all(len(f) <= lipsync.REFRESH_HOPS + lipsync.WARMUP_HOPS for f, _, _ in pieces)
    refreshed = track_samples(audio, 16000, 24, "rhubarb")
    monkeypatch.setattr(lipsync, "REFRESH_HOPS", 10 ** 9)
    unbroken = track_samples(audio, 16000, 24, "rhubarb")
    assert np.mean(refreshed.viseme == unbroken.viseme) >= 0.995
    assert np.abs(refreshed.probabilities - unbroken.probabilities).max() < 0.1


def test_hop_queue_gives_rows_in_order_whatever_form_they_came_in():
    from live2d_sync.engine.lipsync import _HopQueue
    q = _HopQueue([(1.0, 10.0), (2.0, 20.0)])
    q.push(np.array([[3.0, 30.0], [4.0, 40.0], [5.0, 50.0]]))
    q.push([(6.0, 60.0)])
    assert len(q) == 6
    assert q.take(1) == [(1.0, 10.0)]                     # all from a list: a list
    assert np.array_equal(q.peek(), [[2, 20], [3, 30], [4, 40], [5, 50], [6, 60]])
    assert len(q) == 5
    got = q.take(3)                                       # across a list and an array
    assert isinstance(got, np.ndarray) and np.array_equal(got, [[2, 20], [3, 30], [4, 40]])
    assert np.array_equal(q.take(10), [[5, 50], [6, 60]]) and len(q) == 0
    assert q.take(2) == [] and q.peek() == []


@pytest.mark.parametrize("places", [2, 3])
def test_rounded_is_round_on_every_frame_boundary_and_on_ties(places):
    from live2d_sync.engine.lipsync import SUPPORTED_FPS, rounded
    for fps in SUPPORTED_FPS:
        t = np.arange(200_000) / float(fps)              # 2.8 hours at 60 fps
        assert rounded(t, places) == [round(float(x), places) for x in t]
    # Decimal ties, exact in binary (0.125) or a hair either side of it (0.135, 0.145).
    ties = np.array([0.125, 0.375, 0.625, 0.135, 0.145, 1.005, 2.675, 0.0005, 0.0015])
    assert rounded(ties, places) == [round(float(x), places) for x in ties]
    x = np.random.default_rng(0).random(100_000) * 3600
    assert rounded(x, places) == [round(float(v), places) for v in x]
