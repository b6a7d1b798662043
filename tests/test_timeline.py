import numpy as np
from hypothesis import given, settings, strategies as st

from live2d_sync.engine import timeline
from live2d_sync.engine.timeline import REST_CLASS, NoiseFilter, TimelineConfig


def _filter_hop_by_hop(labels, cfg, closed_index, chunks):
    """The noise filter as a loop over hops, fed the same chunks: the rule it implements."""
    out, pending, current = [], [], REST_CLASS

    def decide(final):
        nonlocal current
        while pending and (len(pending) >= cfg.filter_hops or final):
            head = pending[0]
            if head != current:
                need = cfg.closed_filter_hops if head == closed_index else cfg.filter_hops
                run = 0
                for v in pending:
                    if v != head or run >= need:
                        break
                    run += 1
                if run >= need or (final and run == len(pending)):
                    current = head
            out.append(current)
            pending.pop(0)

    i = 0
    for n in chunks:
        pending.extend(labels[i:i + n])
        i += n
        decide(False)
    pending.extend(labels[i:])
    decide(False)
    decide(True)
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 3), max_size=60), st.lists(st.integers(0, 9), max_size=12),
       st.integers(0, 5), st.integers(0, 6), st.integers(0, 3))
def test_noise_filter_follows_its_rule_in_any_chunking(labels, chunks, filter_hops, closed_hops, closed_index):
    """The noise filter emits, chunk by chunk, what the hop-by-hop rule emits, in its loop form
    (a live stream's few hops) and in its array form (a file's blocks) alike."""
    cfg = TimelineConfig(filter_hops=filter_hops, closed_filter_hops=closed_hops)
    want = _filter_hop_by_hop(labels, cfg, closed_index, chunks)
    saved = timeline._LOOP_HOPS
    try:
        for loop_hops in (0, 5, 10 ** 9):
            timeline._LOOP_HOPS = loop_hops
            nf = NoiseFilter(cfg, closed_index)
            got, i = [], 0
            for n in chunks:
                out = nf.push(np.array(labels[i:i + n], np.int64))
                assert out.dtype == np.int64
                got += out.tolist()
                i += n
            got += nf.push(np.array(labels[i:], np.int64)).tolist() + nf.flush().tolist()
            assert got == want
    finally:
        timeline._LOOP_HOPS = saved


def test_noise_filter_drops_flicker_keeps_closures_and_keeps_timing():
    """A one-hop flicker is dropped; a two-hop closure passes; a shape that holds takes effect
    from its first hop."""
    nf = NoiseFilter(TimelineConfig(), closed_index=6)
    labels = np.array([0, 0, 3, 0, 0, 5, 5, 5, 6, 6, 5, 5, 5, 5], np.int64)
    out = np.concatenate([nf.push(labels), nf.flush()]).tolist()
    assert out == [0, 0, 0, 0, 0, 5, 5, 5, 6, 6, 5, 5, 5, 5]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-30, 5), max_size=300), st.integers(1, 80), st.lists(st.integers(0, 100), max_size=8))
def test_voice_level_is_the_window_max_and_min_in_any_chunking(values, w, chunks):
    """Each hop's loudest and quietest value of the last ``w`` (fewer at the start), carried
    from chunk to chunk, whether a chunk goes the stream's way (a few hops) or a file's."""
    x = np.array(values)
    want = [np.array([fn.reduce(x[max(0, i - w + 1):i + 1]) for i in range(len(x))]) for fn in (np.maximum, np.minimum)]
    level, got, i = timeline.VoiceLevel(w), [], 0
    for n in chunks + [len(x)]:
        part = x[i:i + n]
        i += len(part)
        got.append(level(part))
    for k in range(2):
        assert np.array_equal(np.concatenate([g[k] for g in got]), want[k])


def test_voice_level_is_the_same_whichever_way_each_push_goes():
    """A live stream's pushes go the queue way alone, the array way with a server round's other
    streams (VoiceLevel.push_many) or the file way, from one push to the next: every hop reads
    the same loudest and quietest value of its window as one pass over the whole, ties included."""
    rng = np.random.default_rng(7)
    for _ in range(400):
        w = int(rng.integers(1, 40))
        x = rng.integers(-6, 7, size=int(rng.integers(0, 250))).astype(np.float64)
        want = [np.array([fn.reduce(x[max(0, i - w + 1):i + 1]) for i in range(len(x))]) for fn in (np.maximum, np.minimum)]
        level, other, got, i = timeline.VoiceLevel(w), timeline.VoiceLevel(w), [], 0
        while i < len(x):
            way, part = rng.choice(["queue", "rows", "file"]), x[i:i + int(rng.integers(1, 90))]
            if way == "rows" and len(part) <= w:
                peak, floor = timeline.VoiceLevel.push_many([other, level], np.stack([part[::-1], part]))
                got.append((peak[1], floor[1]))
            elif way == "file" and len(part) > timeline._QUEUE_HOPS:
                got.append(level(part))
            else:
                # The queue way, a few hops at a time as a live push brings them.
                for k in range(0, len(part), 4):
                    got.append(tuple(np.array(v) for v in zip(*level.push_values(part[k:k + 4].tolist()))))
            i += len(part)
        for k in range(2):
            assert np.array_equal(np.concatenate([g[k] for g in got] + [np.zeros(0)]), want[k])


def _log_energy(dbfs):
    """Log-energy of a 25 ms window (400 samples) at this RMS level, as the features compute it."""
    return np.log(400 * (10 ** (np.asarray(dbfs, dtype=np.float64) / 20)) ** 2)


def test_silence_level_follows_a_quiet_voice_and_not_the_room():
    """Where a voice was heard in the last 3 s, silence is 55 dB under its loudest hop when that is
    under -65 dBFS; a room with no voice, and a voice peaking over -10 dBFS, keep the fixed -65
    dBFS; the voice's level reads the same in any chunking."""
    cfg = TimelineConfig()
    fixed = cfg.silence_log_energy
    room = np.full(200, -80.0)                                      # 2 s of a quiet room
    quiet_voice = np.tile([-45.0, -60.0, -85.0, -62.0], 100)        # peaks at -45 dBFS
    loud_voice = np.tile([-5.0, -40.0, -68.0, -45.0], 100)
    voice = timeline.VoiceLevel(300)

    def level(dbfs):
        return timeline.silence_level(*voice(_log_energy(dbfs)), cfg)

    got = level(np.concatenate([room, quiet_voice]))
    assert np.all(got[:200] == fixed)                              # the room alone: no voice yet
    assert np.allclose(got[200:], _log_energy(-45.0 - 55))         # under the quiet voice
    voice.reset()
    assert np.all(level(loud_voice) == fixed)                      # -5 - 55 is over -65
    # Off: the fixed level everywhere.
    voice.reset()
    off = timeline.silence_level(*voice(_log_energy(quiet_voice)), TimelineConfig(silence_below_voice_db=0))
    assert np.all(off == fixed)
    # Hop by hop and in uneven blocks: the same levels.
    e = _log_energy(np.concatenate([room, quiet_voice, room * 0 - 100, loud_voice]))
    voice.reset()
    whole = voice(e)
    voice.reset()
    parts = [voice(e[a:b]) for a, b in ((0, 1), (1, 2), (2, 250), (250, 251), (251, len(e)))]
    assert all(np.array_equal(w, np.concatenate([p[k] for p in parts])) for k, w in enumerate(whole))


def test_rest_on_silence_rests_silent_hops_unless_off():
    """The rest pass shows the rest mouth on silent hops only, and nowhere when switched off."""
    labels = np.array([3, 1, 3, 2, 2, 2])
    silent = np.array([False, False, False, True, True, True])
    assert timeline.RestOnSilence(TimelineConfig())(labels, silent).tolist() == [3, 1, 3] + [REST_CLASS] * 3
    assert timeline.RestOnSilence(TimelineConfig(rest_on_silence=False))(labels, silent).tolist() == labels.tolist()
