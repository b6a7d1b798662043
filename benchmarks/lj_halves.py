"""The pack's LJSpeech clips split in two for `adapt` (benchmarks/adapt_eval.py, docs/adapt.md):
OUT/lj_even (LJ001-0002, -0004, ...) and OUT/lj_odd, each with the clips' audio, transcript and
phone alignment (linked, not copied) and a manifest. `adapt` reads only the audio and the .txt.

    python benchmarks/lj_halves.py ../shared/data/real_dev data
"""
import argparse
import sys
from pathlib import Path

from live2d_sync.training.corpus import read_manifest, write_manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("pack", help="the developer pack (real_dev)")
    ap.add_argument("out", help="folder to make lj_even and lj_odd in")
    a = ap.parse_args(argv)
    src = Path(a.pack)
    rows = read_manifest(src)
    lj = [r for r in rows if r["id"].startswith("LJ")]
    for name, parity in (("lj_even", 0), ("lj_odd", 1)):
        d = Path(a.out) / name
        d.mkdir(parents=True, exist_ok=True)
        keep = [r for r in lj if int(r["id"][-1]) % 2 == parity]
        write_manifest(d, keep, tuple(rows[0]))
        for r in keep:
            for ext in (".wav", ".txt", ".phones.tsv"):
                link = d / f"{r['id']}{ext}"
                if not link.exists():
                    link.symlink_to((src / f"{r['id']}{ext}").resolve())
        print(f"{d}: {len(keep)} clips, {sum(float(r['duration_s']) for r in keep) / 60:.2f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
