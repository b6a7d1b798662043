"""The training path end to end on a tiny corpus rendered here: corpus -> train -> ONNX -> engine."""
import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the 'train' extra")

from live2d_sync.training.corpus import build_corpus, read_manifest  # noqa: E402
from live2d_sync.engine.lipsync import LipSync  # noqa: E402
from live2d_sync.engine.model import VisemeModel  # noqa: E402
from live2d_sync.training.train import TrainConfig, _torch_model, export_onnx, train  # noqa: E402
from live2d_sync.engine.visemes import KNOWN_PHONES, SILENCE, read_phones, split_phone  # noqa: E402


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    text = tmp_path_factory.mktemp("text") / "s.txt"
    text.write_text("t1\tThe boy was there when the sun rose.\nt2\tMy mom bought five blue pumpkins.\n")
    out = tmp_path_factory.mktemp("corpus")
    build_corpus(text, out, variants_per_voice=1, engines=("flite", "festival"), jobs=2, progress=False)
    return out


def test_corpus_layout(tiny_corpus):
    """Every voice renders every sentence: wav, txt and phones that cover the file, in the manifest."""
    import soundfile as sf

    rows = read_manifest(tiny_corpus)
    engines = {r["engine"] for r in rows}
    assert engines == {"flite", "festival"}
    assert len({r["speaker"] for r in rows}) == 8         # flite's five and festival's three
    for r in rows:
        info = sf.info(str(tiny_corpus / f"{r['id']}.wav"))
        assert info.samplerate == 16000 and info.channels == 1
        phones = read_phones(tiny_corpus / f"{r['id']}.phones.tsv")
        assert phones[0][0] == 0 and phones[-1][1] == pytest.approx(info.duration, abs=0.002)
        assert all(a[1] == pytest.approx(b[0]) for a, b in zip(phones, phones[1:]))
        assert all(split_phone(p)[0] in KNOWN_PHONES | SILENCE for _, _, p in phones)
        assert (tiny_corpus / f"{r['id']}.txt").read_text().strip()


def test_rebuild_skips_done(tiny_corpus):
    before = {p.name: p.stat().st_mtime for p in tiny_corpus.glob("*.wav")}
    text = tiny_corpus.parent / "again.txt"
    text.write_text("t1\tThe boy was there when the sun rose.\nt2\tMy mom bought five blue pumpkins.\n")
    build_corpus(text, tiny_corpus, variants_per_voice=1, engines=("flite", "festival"), progress=False)
    assert {p.name: p.stat().st_mtime for p in tiny_corpus.glob("*.wav")} == before


def test_train_export_and_run(tiny_corpus, tmp_path):
    """A short run writes an ONNX model whose metadata the engine reads and runs with."""
    cfg = TrainConfig(hidden_size=16, epochs=1, steps_per_epoch=3, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, delay_hops=3)
    out = tmp_path / "tiny.onnx"
    report = train([tiny_corpus], out, cfg, name="tiny", log=lambda *_: None)
    assert report["steps"] == 3 and out.exists()
    m = VisemeModel(out)
    assert m.info.name == "tiny" and m.info.delay_hops == 3 and m.info.hidden_size == 16
    assert m.info.training["utterances"] > 0
    # The settings it was trained with travel with it.
    assert m.info.training["settings"]["delay_hops"] == 3 and m.info.training["settings"]["seq_hops"] == 200
    ls = LipSync(model=m)
    assert ls.lookahead_ms == pytest.approx(12.5 + 20 + 30 + 20)
    frames = ls.push(np.random.default_rng(0).normal(0, 0.1, 16000).astype(np.float32)) + ls.flush()
    assert len(frames) == 24


def test_torch_and_onnx_agree(tmp_path):
    """The exported graph computes what the torch model does, state carried across calls."""
    cfg = TrainConfig(hidden_size=24)
    torch.manual_seed(0)
    model = _torch_model(cfg, np.zeros(28), np.ones(28))
    export_onnx(model, cfg, tmp_path / "m.onnx", "agree", {})
    onnx_model = VisemeModel(tmp_path / "m.onnx")
    x = np.random.default_rng(1).normal(size=(1, 120, 28)).astype(np.float32)
    with torch.no_grad():
        h = torch.zeros(1, 1, 24)
        logits, _, _ = model(torch.from_numpy(x), h, h)
        want = torch.softmax(logits, -1).numpy()
    state = onnx_model.initial_state()
    got = []
    for a, b in [(0, 7), (7, 50), (50, 120)]:
        p, state = onnx_model.run(x[:, a:b], state)
        got.append(p)
    assert np.allclose(np.concatenate(got, axis=1), want, atol=1e-5)


def test_shipped_model_metadata():
    """The shipped model carries its feature settings, classes and training record."""
    m = VisemeModel()
    assert m.info.features.dim == 28 and m.info.features.hop_ms == 10 and m.info.features.win_ms == 25
    assert len(m.info.classes) == 17
    assert json.dumps(m.info.training)


def test_label_jitter_moves_boundaries_within_bounds():
    """Jittered labels keep the phone order, move each boundary by at most the jitter, and
    leave a closure's edges where they are."""
    from live2d_sync.engine.features import FeatureConfig
    from live2d_sync.training.train import CLOSED_CLASS, _labels

    phones = [(0.0, 0.1, "sil"), (0.1, 0.16, "M"), (0.16, 0.3, "AA1"), (0.3, 0.36, "T"), (0.36, 0.5, "sil")]
    exact = _labels(phones, 50, FeatureConfig())
    rng = np.random.default_rng(0)
    moved = 0
    for _ in range(20):
        j = _labels(phones, 50, FeatureConfig(), 1.0, 20.0, rng)
        runs = [int(v) for i, v in enumerate(j) if i == 0 or v != j[i - 1]]
        assert runs == [int(v) for i, v in enumerate(exact) if i == 0 or v != exact[i - 1]]
        changes = np.flatnonzero(np.diff(j)) + 1
        assert np.all(np.abs(changes - (np.flatnonzero(np.diff(exact)) + 1)) <= 2)
        assert np.array_equal(j == CLOSED_CLASS, exact == CLOSED_CLASS)
        moved += not np.array_equal(j, exact)
    assert moved >= 15


def test_fine_tuning_starts_from_the_shipped_models_members_exactly(tmp_path):
    """The shipped ensemble splits into member models whose torch weights give its probabilities."""
    from dataclasses import replace

    from live2d_sync.engine.model import shipped_float_model_path
    from live2d_sync.training.train import onnx_architecture, split_ensemble, state_from_onnx

    path = shipped_float_model_path()
    shipped = VisemeModel(path)
    assert len(shipped.info.members) >= 2
    with pytest.raises(ValueError, match="ensemble"):
        onnx_architecture(path)
    members = split_ensemble(path, tmp_path)
    assert len(members) == len(shipped.info.members)
    x = np.random.default_rng(3).standard_normal((1, 40, shipped.info.features.dim)).astype(np.float32)
    want, _ = shipped.run(x, shipped.initial_state())
    total = 0
    for m in members:
        cfg = replace(TrainConfig(), **onnx_architecture(m))
        model = _torch_model(cfg, np.zeros(cfg.features.dim), np.ones(cfg.features.dim))
        model.load_state_dict(state_from_onnx(m, cfg))
        h = torch.zeros(1, 1, cfg.hidden_size)
        logits, _, _ = model(torch.from_numpy(x), h, h.clone())
        total = total + torch.softmax(logits, -1).detach().numpy()
        assert VisemeModel(m).info.features == shipped.info.features
    np.testing.assert_allclose(total / len(members), want, atol=1e-5)
    with pytest.raises(ValueError, match="hidden_size"):
        state_from_onnx(members[0], replace(cfg, hidden_size=cfg.hidden_size + 1))


def test_phone_labels_follow_the_phones():
    """The auxiliary head's targets: each hop's phone, silence for pauses and gaps."""
    from live2d_sync.training.train import AUX_PHONES, _phone_labels

    phones = [(0.0, 0.05, "sil"), (0.05, 0.10, "P"), (0.10, 0.20, "AA1"), (0.25, 0.30, "T")]
    got = [AUX_PHONES[i] for i in _phone_labels(phones, 32, TrainConfig().features)]
    assert got[:5] == ["sil"] * 5 and got[5:10] == ["P"] * 5 and got[10:20] == ["AA"] * 10
    assert got[20:25] == ["sil"] * 5 and got[25:30] == ["T"] * 5 and got[30:] == ["sil"] * 2
    # Sped up by 2: the same phones in half the hops.
    fast = [AUX_PHONES[i] for i in _phone_labels(phones, 16, TrainConfig().features, time_scale=2.0)]
    assert fast[2:6] == ["P", "P", "P", "AA"]


def test_fine_tune_with_phone_head_and_mean_normalisation(tiny_corpus, tmp_path):
    """Mean normalisation starts from the training voices' mean; fine-tuning keeps the model's settings."""
    from live2d_sync.engine.features import FeatureConfig

    cfg = TrainConfig(hidden_size=16, epochs=1, steps_per_epoch=2, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, aux_phone_weight=0.5, features=FeatureConfig(cmn_ms=2000))
    first = tmp_path / "first.onnx"
    train([tiny_corpus], first, cfg, log=lambda *_: None)
    feats = VisemeModel(first).info.features
    assert feats.cmn_ms == 2000 and len(feats.cmn_init) == feats.n_mfcc
    assert feats.cmn_init[0] < -5            # c0 of speech: the log of small mel energies
    # The fine-tune asks for another size and no normalisation; the model's own settings win.
    again = tmp_path / "again.onnx"
    report = train([tiny_corpus], again, TrainConfig(hidden_size=99, epochs=1, steps_per_epoch=1, batch_size=2,
                   seq_hops=200, workers=0, threads=1, val_sentences=0.5), init=first, log=lambda *_: None)
    m = VisemeModel(again)
    assert m.info.hidden_size == 16 and m.info.features == feats
    assert report["init"] == str(first)


def test_fine_tune_can_move_the_delay(tiny_corpus, tmp_path):
    """A fine-tune asked for another delay keeps the start's weights' shape and reports the new delay."""
    cfg = TrainConfig(hidden_size=12, delay_hops=2, epochs=1, steps_per_epoch=1, batch_size=2, seq_hops=200,
                      workers=0, threads=1, val_sentences=0.5)
    start = tmp_path / "start.onnx"
    train([tiny_corpus], start, cfg, log=lambda *_: None)
    logs = []
    moved, kept = tmp_path / "moved.onnx", tmp_path / "kept.onnx"
    train([tiny_corpus], moved, replace(cfg, delay_hops=4), init=start, retarget_delay=True, log=logs.append)
    train([tiny_corpus], kept, replace(cfg, delay_hops=4), init=start, log=lambda *_: None)
    assert VisemeModel(moved).info.delay_hops == 4 and VisemeModel(moved).info.hidden_size == 12
    assert VisemeModel(kept).info.delay_hops == 2
    assert any("from delay 2 to 4 hops" in str(line) for line in logs)
    # The engine follows the model's delay: 20 ms more lookahead.
    assert LipSync(model=moved).lookahead_ms == LipSync(model=start).lookahead_ms + 20


@pytest.fixture(scope="module")
def two_tiny_models(tiny_corpus, tmp_path_factory):
    """Two tiny models trained from one start (so they can be averaged as well as ensembled)."""
    d = tmp_path_factory.mktemp("models")
    cfg = TrainConfig(hidden_size=12, epochs=1, steps_per_epoch=2, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5)
    train([tiny_corpus], d / "start.onnx", cfg, log=lambda *_: None)
    for seed in (1, 2):
        train([tiny_corpus], d / f"ft{seed}.onnx", TrainConfig(**{**cfg.__dict__, "seed": seed}),
              init=d / "start.onnx", log=lambda *_: None)
    return d / "ft1.onnx", d / "ft2.onnx"


def _probs(path, x):
    m = VisemeModel(path)
    p, _ = m.run(x, m.initial_state(len(x)))
    return p


def test_ensemble_averages_its_members_and_streams_like_one_model(two_tiny_models, tmp_path, speech_16k):
    """An ensemble's output is its members' mean; the engine streams it as it streams one model."""
    from live2d_sync.training.train import ensemble_onnx

    a, b = two_tiny_models
    out = tmp_path / "ens.onnx"
    ensemble_onnx([a, b], out, closed_gain=1.3)
    x = np.random.default_rng(0).standard_normal((2, 50, 28)).astype(np.float32)
    np.testing.assert_allclose(_probs(out, x), (_probs(a, x) + _probs(b, x)) / 2, atol=1e-6)
    m = VisemeModel(out)
    assert m.info.members == (12, 12) and m.info.hidden_size == 24 and m.info.closed_gain == 1.3
    assert [r["model"] for r in m.info.training["ensemble"]] == [a.name, b.name]
    # Streaming in chunks equals one pass over the file (with a pause, so a tiny model's
    # track still holds more than one shape: the rest in the pause at least).
    audio = np.concatenate([speech_16k, np.zeros(8000, np.float32), speech_16k])
    ls = LipSync(model=m)
    streamed = [f.viseme for i in range(0, len(audio), 1234) for f in ls.push(audio[i:i + 1234])]
    streamed += [f.viseme for f in ls.flush()]
    ls.reset()
    whole = [f.viseme for f in ls.push(audio) + ls.flush()]
    assert streamed == whole and len(set(whole)) > 1
    with pytest.raises(ValueError, match="ensemble"):
        train([], tmp_path / "x.onnx", TrainConfig(), init=out)
    # Split again (the two share their start's normalisation, which the file stores once),
    # each member gives its model's probabilities.
    from live2d_sync.training.train import split_ensemble
    for original, member in zip((a, b), split_ensemble(out, tmp_path / "split")):
        np.testing.assert_allclose(_probs(member, x), _probs(original, x), atol=1e-6)


def test_weight_average_of_fine_tunes(two_tiny_models, tiny_corpus, tmp_path):
    """Averaging weights gives each tensor's mean; models from other starts are refused."""
    import onnx
    from onnx import numpy_helper

    from live2d_sync.training.train import average_onnx

    a, b = two_tiny_models
    out = tmp_path / "soup.onnx"
    average_onnx([a, b], out, weights=[3, 1], closed_gain=1.2)
    t = [{i.name: numpy_helper.to_array(i) for i in onnx.load(str(p)).graph.initializer} for p in (a, b, out)]
    for k in t[0]:
        np.testing.assert_allclose(t[2][k], 0.75 * t[0][k] + 0.25 * t[1][k], atol=1e-6)
    assert VisemeModel(out).info.closed_gain == 1.2
    other = tmp_path / "other.onnx"
    cfg = TrainConfig(hidden_size=12, epochs=1, steps_per_epoch=1, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, seed=7)
    train([tiny_corpus], other, cfg, log=lambda *_: None)
    with pytest.raises(ValueError, match="normalisation"):
        average_onnx([a, other], tmp_path / "bad.onnx")


def test_vocal_tract_perturbation_changes_features_not_labels(tiny_corpus):
    """With VTLP on, a training sequence hears another vocal tract: same labels, other features."""
    from live2d_sync.training.train import _Examples

    corpora = [(tiny_corpus, r["id"]) for r in read_manifest(tiny_corpus)]
    made = {}
    for p in (0.0, 1.0):
        cfg = TrainConfig(seq_hops=200, stream_start_prob=1.0, augment_prob=0.0, vtlp_prob=p)
        made[p] = _Examples(corpora, cfg).make(np.random.default_rng(5))
    assert np.array_equal(made[0.0][1], made[1.0][1])
    assert made[0.0][0].shape == made[1.0][0].shape
    assert not np.allclose(made[0.0][0][:, :13], made[1.0][0][:, :13])


def test_fine_tune_from_a_checkpoint_keeps_its_settings(tiny_corpus, tmp_path):
    """A torch checkpoint, like an ONNX start, brings its own size and delay (its phone head is
    dropped when the fine-tune has none); a bad one is named."""
    cfg = TrainConfig(hidden_size=12, delay_hops=3, epochs=1, steps_per_epoch=1, batch_size=2, seq_hops=200,
                      workers=0, threads=1, val_sentences=0.5, aux_phone_weight=0.5)
    ck = tmp_path / "start.pt"
    train([tiny_corpus], tmp_path / "start.onnx", cfg, checkpoint=ck, log=lambda *_: None)
    logs = []
    again = tmp_path / "again.onnx"
    train([tiny_corpus], again, TrainConfig(hidden_size=99, epochs=1, steps_per_epoch=1, batch_size=2, seq_hops=200,
                                            workers=0, threads=1, val_sentences=0.5), init=ck, log=logs.append)
    info = VisemeModel(again).info
    assert info.hidden_size == 12 and info.delay_hops == 3
    assert any("using its delay_hops, hidden_size" in str(line) for line in logs)
    moved = tmp_path / "moved.onnx"
    train([tiny_corpus], moved, replace(cfg, delay_hops=5), init=ck, retarget_delay=True, log=lambda *_: None)
    assert VisemeModel(moved).info.delay_hops == 5
    bad = tmp_path / "notes.pt"
    bad.write_text("not weights")
    with pytest.raises(ValueError, match="notes.pt is not a live2d-sync checkpoint"):
        train([tiny_corpus], tmp_path / "x.onnx", cfg, init=bad, log=lambda *_: None)


def test_frequency_masking_changes_the_spectrum_not_the_labels(tiny_corpus):
    """With --mel-gap-prob the training features lose a band's detail; labels and energy stay."""
    from live2d_sync.engine.features import LOG_ENERGY_INDEX
    from live2d_sync.training.train import _Examples

    corpora = [(tiny_corpus, r["id"]) for r in read_manifest(tiny_corpus)]
    # Sequences longer than any example: padded, never cut, so both runs draw the same audio.
    cfg = TrainConfig(seq_hops=8000, vtlp_prob=0.0, augment_prob=0.0)
    plain = _Examples(corpora, cfg).make(np.random.default_rng(5))
    masked = _Examples(corpora, replace(cfg, mel_gap_prob=1.0)).make(np.random.default_rng(5))
    np.testing.assert_array_equal(plain[1], masked[1])
    np.testing.assert_array_equal(plain[0][:, LOG_ENERGY_INDEX], masked[0][:, LOG_ENERGY_INDEX])
    assert not np.allclose(plain[0], masked[0])


def test_dropout_changes_training_not_the_exported_model(tiny_corpus, tmp_path):
    """--dropout draws different weights from the same seed; the model it writes is deterministic."""
    cfg = TrainConfig(hidden_size=16, epochs=1, steps_per_epoch=3, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5)
    plain, dropped = tmp_path / "plain.onnx", tmp_path / "dropped.onnx"
    train([tiny_corpus], plain, cfg, name="plain", log=lambda *_: None)
    train([tiny_corpus], dropped, replace(cfg, dropout=0.5), name="dropped", log=lambda *_: None)
    a, b = VisemeModel(plain), VisemeModel(dropped)
    from live2d_sync.engine.model import META_PREFIX

    recorded = json.loads(b._session.get_modelmeta().custom_metadata_map[META_PREFIX + "train_config"])
    assert recorded["dropout"] == 0.5
    x = np.random.default_rng(2).normal(size=(1, 150, 28)).astype(np.float32)
    pa, _ = a.run(x, a.initial_state())
    pb, _ = b.run(x, b.initial_state())
    assert not np.allclose(pa, pb)
    again, _ = b.run(x, b.initial_state())
    np.testing.assert_array_equal(pb, again)


def test_soft_loss_on_one_hot_teacher_equals_the_weighted_label_loss():
    """A teacher as sure as the labels teaches exactly what the labels do, closure weights included."""
    from live2d_sync.training.train import _soft_loss

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 30, 12, generator=g)
    labels = torch.randint(0, 12, (2, 30), generator=g)
    labels[1, 25:] = -1                                   # padding, ignored by both
    w = torch.rand(12, generator=g) + 0.5
    one_hot = torch.nn.functional.one_hot(labels.clamp(min=0), 12).float()
    hard = torch.nn.CrossEntropyLoss(weight=w, ignore_index=-1)(logits.reshape(-1, 12), labels.reshape(-1))
    assert _soft_loss(logits, one_hot, labels, w).item() == pytest.approx(hard.item(), rel=1e-5)


def test_distillation_moves_the_student_towards_its_teacher(two_tiny_models, tiny_corpus, tmp_path):
    """Trained on a teacher's probabilities, a model ends nearer the teacher than trained on labels alone."""
    from live2d_sync.engine.features import compute_features
    from live2d_sync.training.corpus import load_utterance

    _, start = two_tiny_models
    cfg = TrainConfig(hidden_size=12, epochs=1, steps_per_epoch=40, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, lr=1e-2)
    # A teacher of its own start and seed, so that it disagrees with the student's start.
    teacher = tmp_path / "teacher.onnx"
    train([tiny_corpus], teacher, replace(cfg, seed=5, hidden_size=20), log=lambda *_: None)
    taught, plain = tmp_path / "taught.onnx", tmp_path / "plain.onnx"
    report = train([tiny_corpus], taught, replace(cfg, distill_weight=1.0), init=start, teacher=teacher,
                   log=lambda *_: None)
    train([tiny_corpus], plain, cfg, init=start, log=lambda *_: None)
    assert report["teacher"]["distill_weight"] == 1.0
    uid = read_manifest(tiny_corpus)[0]["id"]
    x = compute_features(load_utterance(tiny_corpus, uid)[0], VisemeModel(start).info.features)[None]
    pt = _probs(teacher, x)

    def kl(path):
        return float((pt * (np.log(pt) - np.log(_probs(path, x)))).sum(-1).mean())
    assert kl(taught) < kl(plain)
    assert kl(taught) < kl(start)


def test_a_teacher_that_describes_another_hop_is_refused(two_tiny_models, tiny_corpus, tmp_path):
    """A teacher with another delay would teach the wrong hop's mouth: refused, naming both delays."""
    teacher, _ = two_tiny_models
    cfg = TrainConfig(hidden_size=12, epochs=1, steps_per_epoch=1, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, delay_hops=4, distill_weight=0.5)
    with pytest.raises(ValueError, match="delay of 2 hops.*4"):
        train([tiny_corpus], tmp_path / "x.onnx", cfg, teacher=teacher, log=lambda *_: None)


def test_false_closure_loss_covers_only_the_hops_taken_for_closures():
    """The loss is -log(1 - P(closed)) over stop, nasal and F/V hops; other hops and padding add nothing."""
    from live2d_sync.training.train import CLOSED_CLASS, CONFUSABLE_WITH_CLOSED, _false_closure_loss
    from live2d_sync.engine.visemes import N_JOINT

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 20, N_JOINT, generator=g)
    labels = torch.full((2, 20), CLOSED_CLASS)
    assert _false_closure_loss(logits, labels).item() == 0.0
    labels[0, 3], labels[1, 7], labels[1, 8] = CONFUSABLE_WITH_CLOSED[0], CONFUSABLE_WITH_CLOSED[1], -1
    p = torch.softmax(logits, -1)[..., CLOSED_CLASS]
    want = -(torch.log(1 - p[0, 3]) + torch.log(1 - p[1, 7])) / 2
    assert _false_closure_loss(logits, labels).item() == pytest.approx(want.item(), rel=1e-5)


def test_false_closure_weight_makes_closures_unlikely_at_stops(two_tiny_models, tiny_corpus, tmp_path):
    """Fine-tuned with the false-closure loss, a model gives the closed mouth less weight at T, D, N, K, F, V."""
    from live2d_sync.training.corpus import load_utterance
    from live2d_sync.engine.features import compute_features
    from live2d_sync.training.train import CLOSED_CLASS, CONFUSABLE_WITH_CLOSED, _labels

    _, start = two_tiny_models
    cfg = TrainConfig(hidden_size=12, epochs=1, steps_per_epoch=60, batch_size=2, seq_hops=200, workers=0,
                      threads=1, val_sentences=0.5, lr=1e-2)
    weighted, plain = tmp_path / "weighted.onnx", tmp_path / "plain.onnx"
    train([tiny_corpus], weighted, replace(cfg, false_closure_weight=10.0), init=start, log=lambda *_: None)
    train([tiny_corpus], plain, cfg, init=start, log=lambda *_: None)
    fc, d = VisemeModel(start).info.features, VisemeModel(start).info.delay_hops
    at_stops = {}
    for path in (weighted, plain):
        ps = []
        for r in read_manifest(tiny_corpus):
            audio, phones = load_utterance(tiny_corpus, r["id"])
            x = compute_features(audio, fc)
            y = _labels(phones, len(x), fc)
            p = _probs(path, x[None])[0, d:, CLOSED_CLASS]      # step t describes hop t - d
            ps.append(p[np.isin(y[:len(p)], CONFUSABLE_WITH_CLOSED)])
        at_stops[path] = float(np.concatenate(ps).mean())
    assert at_stops[weighted] < 0.9 * at_stops[plain]


def test_snapped_training_labels_are_the_snapped_phones(tiny_corpus):
    """With --snap-closures-ms, training and validation labels come from the snapped phones, not the voice's own."""
    from live2d_sync.training.align import snap_closures
    from live2d_sync.training.corpus import load_utterance
    from live2d_sync.engine.features import FeatureConfig
    from live2d_sync.training.train import _clean_set, _labels

    fc = FeatureConfig()
    changed = 0
    for r in read_manifest(tiny_corpus):
        u = (tiny_corpus, r["id"])
        audio, phones = load_utterance(*u)
        (f, exact), = _clean_set([u], [u], fc, 1, 0)
        (_, snapped), = _clean_set([u], [u], fc, 1, 0, TrainConfig(snap_closures_ms=40))
        assert np.array_equal(exact, _labels(phones, len(f), fc))
        assert np.array_equal(snapped, _labels(snap_closures(audio, phones, 16000, 40), len(f), fc))
        changed += int(not np.array_equal(exact, snapped))
    assert changed >= len(read_manifest(tiny_corpus)) // 2


def _vowel(f0_hz: float, formant_hz: float, seconds: float = 1.0, sr: int = 16000) -> np.ndarray:
    """A pulse train at ``f0_hz`` through one resonance at ``formant_hz``: a crude vowel."""
    from scipy.signal import lfilter

    n = int(seconds * sr)
    pulses = np.zeros(n)
    pulses[::int(sr / f0_hz)] = 1.0
    r = np.exp(-np.pi * 120 / sr)               # 120 Hz bandwidth
    a = [1, -2 * r * np.cos(2 * np.pi * formant_hz / sr), r * r]
    x = lfilter([1.0], a, pulses)
    return (0.3 * x / np.abs(x).max()).astype(np.float32)


def test_revoice_moves_pitch_and_formants_apart_and_keeps_the_length():
    pytest.importorskip("pyworld")
    from live2d_sync.training.augment import WORLD_FRAME_MS, import_pyworld, revoice

    pyworld = import_pyworld()
    sr = 16000
    x = _vowel(120.0, 700.0)

    def pitch_and_formant(y):
        s = y.astype(np.float64)
        f0, t = pyworld.dio(s, sr, frame_period=WORLD_FRAME_MS)
        f0 = pyworld.stonemask(s, f0, t, sr)
        env = pyworld.cheaptrick(s, f0, t, sr)
        mid = slice(len(f0) // 4, 3 * len(f0) // 4)
        peak_bin = np.argmax(env[mid].mean(axis=0)[: env.shape[1] // 4])
        return np.median(f0[mid][f0[mid] > 0]), peak_bin * sr / (2 * (env.shape[1] - 1))

    f0, formant = pitch_and_formant(x)
    for f0_ratio, formant_ratio in ((1.6, 1.0), (1.0, 1.2), (0.8, 0.9)):
        y = revoice(x, sr, f0_ratio, formant_ratio)
        assert len(y) == len(x) and y.dtype == np.float32
        g0, g1 = pitch_and_formant(y)
        assert g0 == pytest.approx(f0 * f0_ratio, rel=0.05)
        assert g1 == pytest.approx(formant * formant_ratio, rel=0.08)
        # The same loudness as the original.
        assert np.sqrt(np.mean(y ** 2)) == pytest.approx(np.sqrt(np.mean(x ** 2)), rel=0.02)


def test_revoiced_corpus_keeps_the_labels_and_the_closures(tiny_corpus, tmp_path):
    """Each rendering once more in another voice: the same phones, length and sentence, closures
    still quiet; a rerun redoes nothing."""
    pytest.importorskip("pyworld")
    import soundfile as sf

    from live2d_sync.training.corpus import REVOICE_F0_RATIO, revoice_corpus, revoice_draw

    src = read_manifest(tiny_corpus)[:4]
    out = tmp_path / "rv"
    rows, failed = revoice_corpus(tiny_corpus, out, limit=4, jobs=2, progress=False)
    assert not failed
    assert sorted(r["source_id"] for r in rows) == sorted(r["id"] for r in src)
    assert {r["id"] for r in read_manifest(out)} == {r["id"] for r in rows}
    by_source = {r["id"]: r for r in src}
    ratios = set()
    for r in read_manifest(out):
        s = by_source[r["source_id"]]
        assert r["sentence"] == s["sentence"] and r["id"].endswith("__" + s["sentence"])
        assert read_phones(out / f"{r['id']}.phones.tsv") == read_phones(tiny_corpus / f"{s['id']}.phones.tsv")
        a, sr = sf.read(out / f"{r['id']}.wav")
        b, _ = sf.read(tiny_corpus / f"{s['id']}.wav")
        assert sr == 16000 and len(a) == len(b)
        f0_ratio, _, _ = revoice_draw(s["id"])
        assert REVOICE_F0_RATIO[0] <= f0_ratio <= REVOICE_F0_RATIO[1]
        assert int(r["pitch_pct"]) == round(f0_ratio * 100)
        ratios.add(f0_ratio)
        # Lips closed are still quiet: M, B and P stay well under the vowels, as in the source.
        phones = read_phones(out / f"{r['id']}.phones.tsv")

        def level(x, names):
            segs = [x[int(s * sr):int(e * sr)] for s, e, p in phones if split_phone(p)[0] in names]
            return 10 * np.log10(np.mean(np.concatenate(segs) ** 2) + 1e-12)

        closed, vowels = {"M", "B", "P"}, {"AA", "AE", "AH", "AO", "EH", "IY", "OW", "UW", "AY", "EY"}
        assert level(a, vowels) - level(a, closed) > 0.75 * (level(b, vowels) - level(b, closed))
    assert len(ratios) == 4                       # every rendering gets its own voice
    before = {p.name: p.stat().st_mtime for p in out.glob("*.wav")}
    revoice_corpus(tiny_corpus, out, limit=4, progress=False)
    assert {p.name: p.stat().st_mtime for p in out.glob("*.wav")} == before


def test_revoice_skips_a_broken_rendering_and_names_it(tiny_corpus, tmp_path):
    """One unreadable file in a corpus is reported by id and reason; the others are revoiced."""
    pytest.importorskip("pyworld")
    import shutil

    from live2d_sync.training.corpus import revoice_corpus, write_manifest

    src = tmp_path / "src"
    src.mkdir()
    good, bad = read_manifest(tiny_corpus)[:2]
    for r in (good, bad):
        for ext in (".wav", ".txt", ".phones.tsv"):
            shutil.copy(tiny_corpus / f"{r['id']}{ext}", src / f"{r['id']}{ext}")
    (src / f"{bad['id']}.wav").write_bytes(b"not audio at all")
    write_manifest(src, [good, bad])
    rows, failed = revoice_corpus(src, tmp_path / "rv", jobs=1, progress=False)
    assert [r["source_id"] for r in rows] == [good["id"]]
    assert len(failed) == 1 and failed[0].startswith(bad["id"] + ": ")
