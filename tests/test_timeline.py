import numpy as np
from hypothesis import given, settings, strategies as st

from live2d_sync import timeline
from live2d_sync.timeline import REST_CLASS, NoiseFilter, TimelineConfig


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
