"""Where an export's CPU time goes: one `live2d-sync export` of speech, split by stage.

bench_export.py gives the totals; this splits one run, in a fresh process, into start-up
(imports and model load; the interpreter's own start is not in it), decoding, the feature
steps, the LSTM, the timeline passes and writing, in CPU seconds and page faults, by wrapping
the functions that do each. Page faults are worth watching: arrays allocated afresh for every
block come from the kernel page by page (see docs/experiments.md, feature extraction speed).

    python benchmarks/profile_export.py [--minutes 10] [--format json] [--real-dev DIR]
"""
import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# As the CLI does: one BLAS thread (idle BLAS threads spin and burn CPU time).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10)
    ap.add_argument("--format", default="json")
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    ap.add_argument("--wav", help=argparse.SUPPRESS)  # the measuring child's input
    a = ap.parse_args()
    if a.wav:
        return profile(Path(a.wav), a.format)
    import soundfile as sf

    from bench_export import speech
    from machine import cache_bytecode

    print(cache_bytecode())
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "speech.wav"
        sf.write(wav, speech(Path(a.real_dev), a.minutes), 16000, subtype="PCM_16")
        # A fresh process, as an export is: building the test audio here first would leave
        # the allocator in another state (fewer page faults than a real run has).
        subprocess.run([sys.executable, __file__, "--wav", str(wav), "--format", a.format], check=True)


def profile(wav: Path, fmt: str) -> None:
    t0, f0 = time.process_time(), _faults()
    import live2d_sync.cli as cli
    from live2d_sync.engine import audio
    from live2d_sync.engine import formats as export
    from live2d_sync.engine import features
    from live2d_sync.engine import lipsync
    from live2d_sync.engine import timeline
    from live2d_sync.engine.model import load_model

    load_model()
    startup = (time.process_time() - t0, _faults() - f0)

    import soundfile as sf

    stages: dict[str, list] = {}
    inner: list[list] = []   # per open call: CPU and faults of the wrapped calls inside it

    def wrap(owner, name, stage):
        fn = getattr(owner, name)

        def timed(*args, **kw):
            inner.append([0.0, 0])
            t, f = time.process_time(), _faults()
            try:
                return fn(*args, **kw)
            finally:
                dt, df = time.process_time() - t, _faults() - f
                sub = inner.pop()
                if inner:
                    inner[-1][0] += dt
                    inner[-1][1] += df
                # A stage's own time: the flush runs the LSTM from inside _model_step.
                s = stages.setdefault(stage, [0.0, 0, 0])
                s[0] += dt - sub[0]
                s[1] += df - sub[1]
                s[2] += 1
        setattr(owner, name, timed)

    wrap(sf.SoundFile, "read", "decode (libsndfile)")
    wrap(audio, "to_mono", "decode (to mono)")
    wrap(audio.Resampler, "push", "resample")
    wrap(features.FeatureStream, "push_windows", "features: pre-emphasis, framing")
    wrap(features.FeatureStream, "static_features", "features: FFT, mel, log, DCT")
    wrap(features.FeatureStream, "push_static", "features: deltas")
    wrap(lipsync.LipSync, "_read_level", "voice level, silence, level match")
    wrap(lipsync.LipSync, "_pieces", "pause cuts")
    wrap(lipsync, "_run_rows", "LSTM (onnxruntime)")
    wrap(lipsync.LipSync, "_model_step", "mouth-set decisions, rest")
    wrap(timeline.NoiseFilter, "push", "noise filter")
    wrap(lipsync.LipSync, "_intensity", "intensity")
    wrap(lipsync.LipSync, "_emit_frames", "frames, hold")
    wrap(export, "write_track", "write " + fmt)

    seconds = sf.info(str(wav)).duration
    t1, f1 = time.process_time(), _faults()
    cli.main(["export", str(wav), "-o", str(wav.with_suffix(".out")), "--format", fmt, "-q"])
    run = (time.process_time() - t1, _faults() - f1)
    print(f"{seconds / 60:.1f} min of speech, format {fmt}: start-up {startup[0]:.3f} s CPU, "
          f"export {run[0]:.3f} s CPU ({seconds / run[0]:.0f}x real time; with start-up "
          f"{seconds / (run[0] + startup[0]):.0f}x)\n")
    print("| stage | CPU s | share of export | page faults | calls |")
    print("|---|---|---|---|---|")
    print(f"| start-up (imports, model load) | {startup[0]:.3f} | | {startup[1]} | |")
    for name, (cpu, faults, calls) in sorted(stages.items(), key=lambda kv: -kv[1][0]):
        print(f"| {name} | {cpu:.3f} | {cpu / run[0]:.0%} | {faults} | {calls} |")
    rest = run[0] - sum(s[0] for s in stages.values())
    print(f"| everything else | {rest:.3f} | {rest / run[0]:.0%} | | |")
    from machine import describe  # after the measurement: it runs a matrix product of its own

    print("\n" + describe())


if __name__ == "__main__":
    main()
