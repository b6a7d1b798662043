"""Offline export speed: the whole `live2d-sync export` process on 10 minutes of speech.

Builds a 10-minute WAV from the real recordings (repeated), runs the export command in a
child process and reports its CPU time (user + system, so thread pools count too) against
the audio's length, for each format; then a per-stage split measured in-process.

    python benchmarks/bench_export.py [--minutes 10] [--real-dev ../shared/data/real_dev] [--model M.onnx]
    python benchmarks/bench_export.py --no-pauses     # the same speech with its pauses taken out
    python benchmarks/bench_export.py --against OTHER_CHECKOUT [--pairs 10]   # two checkouts, taking turns

``--no-pauses`` drops every 10 ms window quieter than 35 dB under the clip's loudest, so the
file is one long run of speech with no pause where the engine could reset the LSTM.

``--against`` runs this checkout's export and another's (``git worktree add /tmp/old <rev>``)
as whole processes, one after the other, the order swapped every pair, on the speech with and
without its pauses: on a shared machine the same command reads tens of percent apart from one
minute to the next, so two checkouts are compared pair by pair (the median of the pairs'
ratios), not by two separate runs of this script.
"""
import argparse
import os

# As the CLI does: one BLAS thread (idle BLAS threads spin and burn CPU time).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf
from machine import cache_bytecode, describe, lstm_flops_per_hop

HERE = Path(__file__).resolve().parent


def without_pauses(x: np.ndarray, rate: int = 16000, below_db: float = 35.0) -> np.ndarray:
    """``x`` with every 10 ms window more than ``below_db`` under its loudest window removed."""
    n = rate // 100
    w = x[: len(x) // n * n].reshape(-1, n)
    db = 10 * np.log10(np.mean(w.astype(np.float64) ** 2, axis=1) + 1e-12)
    return w[db > db.max() - below_db].reshape(-1)


def speech(real_dev: Path, minutes: float, pauses: bool = True) -> np.ndarray:
    clips = [sf.read(p, dtype="float32")[0] for p in sorted(real_dev.glob("*.wav"))]
    if not pauses:
        clips = [without_pauses(c) for c in clips]
    one = np.concatenate(clips)
    reps = int(np.ceil(minutes * 60 * 16000 / len(one)))
    return np.tile(one, reps)[: int(minutes * 60 * 16000)]


def child_cpu(cmd, env=None, cwd=None) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.time()
    subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=cwd)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), time.time() - t


def export_cmd(wav: Path, out: Path, fmt: str, model_args: list[str]) -> list[str]:
    return [sys.executable, "-m", "live2d_sync.cli", "export", str(wav), "-o", str(out), "--format", fmt, "-q",
            *model_args]


def compare(a, other: Path, model_args: list[str]) -> None:
    """--against: this checkout and ``other`` exporting the same files alternately."""
    import statistics
    this = HERE.parent
    for root in (this, other):
        cache_bytecode(root)
    print(describe())
    print(f"this checkout: {this}; other: {other}; {a.pairs} pairs, whole process CPU s, json\n")
    print("| speech | this checkout: median CPU s (x real time) | other | this / other, median of pairs |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for pauses in (True, False):
            audio = speech(Path(a.real_dev), a.minutes, pauses=pauses)
            seconds = len(audio) / 16000
            wav = Path(tmp) / "speech.wav"
            sf.write(wav, audio, 16000, subtype="PCM_16")
            cpu: dict[Path, list[float]] = {this: [], other: []}
            for k in range(a.pairs):
                for root in (this, other) if k % 2 == 0 else (other, this):
                    cmd = export_cmd(wav, Path(tmp) / "o.json", "json", model_args)
                    # In the checkout's folder: ``python -m`` puts the working folder first on
                    # the path, before PYTHONPATH, so run from elsewhere both would be this one.
                    cpu[root].append(child_cpu(cmd, dict(os.environ, PYTHONPATH=str(root)), cwd=root)[0])
            mt, mo = statistics.median(cpu[this]), statistics.median(cpu[other])
            ratio = statistics.median(t / o for t, o in zip(cpu[this], cpu[other]))
            print(f"| {'with its pauses' if pauses else 'without pauses'} | {mt:.3f} ({seconds / mt:.0f}x) | "
                  f"{mo:.3f} ({seconds / mo:.0f}x) | {ratio:.3f} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10)
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--model", default=None, help="an .onnx model in place of the shipped one")
    ap.add_argument("--no-pauses", action="store_true", help="take the speech's pauses out (see above)")
    ap.add_argument("--memory-minutes", type=float, nargs="*", default=[10, 60],
                    help="also report the export process's peak memory for files this long")
    ap.add_argument("--against", metavar="CHECKOUT", help="compare with another checkout's export (see above)")
    ap.add_argument("--pairs", type=int, default=10, help="with --against: runs of each")
    a = ap.parse_args()
    model_args = ["--model", a.model] if a.model else []
    if a.against:
        return compare(a, Path(a.against).resolve(), model_args)
    audio = speech(Path(a.real_dev), a.minutes, pauses=not a.no_pauses)
    seconds = len(audio) / 16000
    bytecode = cache_bytecode()
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "speech.wav"
        sf.write(wav, audio, 16000, subtype="PCM_16")
        # Start-up (imports, model load) is part of a user's run but not of the per-audio rate.
        base = [sys.executable, "-c", "import live2d_sync.cli as c; import live2d_sync.engine.lipsync, live2d_sync.engine.formats;"
                f"from live2d_sync.engine.model import load_model; load_model({a.model!r})"]
        startup = min(child_cpu(base)[0] for _ in range(a.repeat))
        print(describe())
        print(f"audio: {seconds / 60:.1f} min of speech{' without its pauses' if a.no_pauses else ''}; process start-up (imports + model load): "
              f"{startup:.2f} s CPU ({bytecode})\n")
        print("| format | CPU s (whole process) | x real time | CPU s without start-up | x real time |")
        print("|---|---|---|---|---|")
        for fmt in ("json", "frames"):
            out = Path(tmp) / f"out.{fmt}"
            cmd = export_cmd(wav, out, fmt, model_args)
            cpu = min(child_cpu(cmd)[0] for _ in range(a.repeat))
            print(f"| {fmt} | {cpu:.2f} | {seconds / cpu:.0f} | {cpu - startup:.2f} | {seconds / (cpu - startup):.0f} |")

        print("\n| audio length | peak RSS of `export` (json) |")
        print("|---|---|")
        for minutes in a.memory_minutes:
            long_wav = Path(tmp) / f"long{minutes}.wav"
            with sf.SoundFile(long_wav, "w", 16000, 1, subtype="PCM_16") as f:
                for _ in range(int(np.ceil(minutes * 60 / seconds))):
                    f.write(audio)
            code = ("import resource, sys; from live2d_sync.cli import main; main(sys.argv[1:]); "
                    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
            r = subprocess.run([sys.executable, "-c", code, "export", str(long_wav), "-o", str(Path(tmp) / "l.json"),
                                "-q", *model_args], check=True, capture_output=True, text=True)
            print(f"| {minutes:g} min | {int(r.stdout.split()[-1]) / 1024:.0f} MB |")
            long_wav.unlink()

        from live2d_sync.engine.audio import load_audio
        from live2d_sync.engine.formats import write_track
        from live2d_sync.engine.features import compute_features
        from live2d_sync.engine.lipsync import track_file
        from live2d_sync.engine.model import load_model

        m = load_model(a.model)
        t = time.process_time(); x = load_audio(wav); t_dec = time.process_time() - t
        t = time.process_time(); f = compute_features(x, m.info.features); t_feat = time.process_time() - t
        t = time.process_time(); m.run(f[None], m.initial_state()); t_lstm = time.process_time() - t
        # As export runs it: the pieces between long pauses side by side.
        from live2d_sync.engine.lipsync import LipSync, _run_rows
        ls = LipSync(model=m)
        rows = ls._piece_rows(ls._pieces(f))
        t = time.process_time(); _run_rows(m, rows); t_rows = time.process_time() - t
        t = time.process_time(); tr = track_file(wav, model=m); t_all = time.process_time() - t
        t = time.process_time(); write_track(tr, Path(tmp) / "o.json", "json"); t_w = time.process_time() - t
        print("\n| stage (in-process CPU s) | decode | features | LSTM, one sequence | LSTM, "
              f"{len(rows)} pieces side by side | whole track_file | write json |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {seconds / 60:.0f} min | {t_dec:.3f} | {t_feat:.3f} | {t_lstm:.3f} | {t_rows:.3f} | {t_all:.3f} "
              f"| {t_w:.3f} |")
        gflop = lstm_flops_per_hop(m.info.members, m.info.features.dim) * len(f) / 1e9
        # An int8 model's multiply-adds are counted as float ones: the rate is then above the
        # float32 matrix product's of the machine line.
        kind = " (int8 multiply-adds, counted as float32 ones)" if m.info.int8 else ""
        print(f"\nLSTM arithmetic: {gflop:.1f} GFLOP for {seconds / 60:.0f} min{kind}, run side by side at "
              f"{gflop / t_rows:.0f} GFLOP per CPU second")


if __name__ == "__main__":
    main()
