"""The README's commands work as written.

Every command in README.md's shell blocks (```bash, ```sh, ```shell, ```console) is run, in the
README's order, in one scratch folder that holds the files the README names: `speech.wav` (a
real clip from tests/data) with its transcript `speech.txt`, the same clip as `speech.mp3`, `.flac` and `.ogg`, a `voices/`
folder tree, `puppet.psd`, and `../shared/data/real_dev` (the three clips of tests/data/real in
the developer pack's layout). The README's ```python blocks are run with this Python in the
same kind of folder. A command fails the test if it exits with an error or does not write the
file it names with `-o` / `--out`.

Commands that cannot run here (a microphone, a long-running server, the test suite itself) are
listed in SKIPPED_BY_DESIGN with the reason. A command added to the README is run unless it is
added there too, so each new command gets a decision; an entry whose command left the README
fails the test as well, so the list cannot go stale.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DATA = Path(__file__).parent / "data"

SHELL_LANGS = {"bash", "sh", "shell", "console"}

# Normalised command (shell words joined by one space, comments dropped) -> why it is not run.
SKIPPED_BY_DESIGN = {
    "bash scripts/serve.sh": "installs the package and starts the long-running server",
    "bash scripts/test.sh": "installs system packages and runs the whole suite, this test included",
    "live2d-sync serve": "starts the long-running server (tests/test_server.py covers it)",
    "live2d-sync stream --room main": "needs a microphone and a running server",
    "live2d-sync stream --room main --file speech.wav": "needs a running server (tests/test_server.py streams files)",
    "curl --data-binary @speech.wav http://127.0.0.1:8765/v1/export?format=json":
        "needs a running server (tests/test_server.py posts to /v1/export)",
    "redis-server --port 6379 &": "a long-running Redis (tests/test_server_redis.py starts its own)",
    "live2d-sync serve --port 8765 --redis redis://127.0.0.1:6379/0 &": "long-running replicas (tests/test_server_redis.py)",
    "live2d-sync serve --port 8766 --redis redis://127.0.0.1:6379/0 &": "long-running replicas (tests/test_server_redis.py)",
    "live2d-sync vts --room main": "needs VTube Studio and a running server (tests/test_apps_vts.py uses a stand-in)",
    "live2d-sync vts --file speech.wav --vowels": "needs VTube Studio (tests/test_apps_vts.py uses a stand-in)",
    "live2d-sync vmc --room main": "needs a running server (tests/test_apps_vmc.py follows a room)",
    "live2d-sync adapt my-voice/ -o my-voice.onnx": "trains for minutes on recordings (tests/test_adapt.py runs it on a few seconds)",
}

OUTPUT_FLAGS = ("-o", "--output", "--out")


def readme_blocks(text: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced code block, in order."""
    return [(m[1].strip().lower(), m[2]) for m in re.finditer(r"^```([^\n`]*)\n(.*?)^```\s*$", text, re.M | re.S)]


def shell_commands(body: str, lang: str) -> list[str]:
    """One command per logical line: continuation lines joined, blank and comment lines dropped,
    a console block's `$ ` prompts removed (lines without a prompt there are output)."""
    out, pending = [], ""
    for line in body.splitlines():
        if lang == "console":
            if line.startswith("$ "):
                line = line[2:]
            elif not pending:
                continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        line = pending + line
        pending = ""
        if line.strip() and not line.lstrip().startswith("#"):
            out.append(line.strip())
    if pending.strip():
        out.append(pending.strip())
    return out


def normalised(cmd: str) -> str:
    return " ".join(shlex.split(cmd, comments=True))


def readme_commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    return [c for lang, body in readme_blocks(text) if lang in SHELL_LANGS for c in shell_commands(body, lang)]


def readme_python_blocks() -> list[str]:
    text = README.read_text(encoding="utf-8")
    return [body for lang, body in readme_blocks(text) if lang in ("python", "py")]


def outputs_named(cmd: str) -> list[str]:
    words = shlex.split(cmd, comments=True)
    return [words[i + 1] for i, w in enumerate(words[:-1]) if w in OUTPUT_FLAGS]


def _prepare(tmp: Path) -> Path:
    """The scratch folder the README's commands run in, and its sibling ../shared."""
    import soundfile as sf

    work = tmp / "work"
    work.mkdir()
    speech = DATA / "real" / "LJ001-0002.wav"
    shutil.copy(speech, work / "speech.wav")
    shutil.copy(speech.with_suffix(".txt"), work / "speech.txt")
    audio, rate = sf.read(speech)
    for ext in ("flac", "ogg", "mp3"):
        sf.write(work / f"speech.{ext}", audio, rate)
    voices = work / "voices"
    (voices / "more").mkdir(parents=True)
    for i, wav in enumerate(sorted((DATA / "real").glob("*.wav"))):
        shutil.copy(wav, (voices / "more" if i == 0 else voices) / wav.name)
    shutil.copy(DATA / "puppet.psd", work / "puppet.psd")
    pack = tmp / "shared" / "data" / "real_dev"
    shutil.copytree(DATA / "real", pack)
    # The `live2d-sync` command as pip installs it; where it is not on PATH, a stand-in that
    # runs the same entry point with this Python (found after any real one).
    shim = tmp / "bin"
    shim.mkdir()
    (shim / "live2d-sync").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m live2d_sync.cli "$@"\n')
    (shim / "live2d-sync").chmod(0o755)
    return work


def _env(tmp: Path) -> dict:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", ""), str(tmp / "bin")])
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["MPLBACKEND"] = "Agg"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


@pytest.fixture
def workspace(tmp_path) -> tuple[Path, dict]:
    return _prepare(tmp_path), _env(tmp_path)


def test_readme_has_commands():
    cmds = readme_commands()
    assert len(cmds) >= 10, cmds
    assert any(c.startswith("live2d-sync export") for c in cmds)
    assert readme_python_blocks(), "the README's Python API example is missing"


def test_skipped_commands_are_still_in_the_readme():
    """Every skip names a command the README still has, so the list cannot go stale."""
    present = {normalised(c) for c in readme_commands()}
    stale = sorted(set(SKIPPED_BY_DESIGN) - present)
    assert not stale, f"SKIPPED_BY_DESIGN names commands no longer in README.md: {stale}"


def test_no_commands_outside_fenced_blocks():
    """Indented code blocks would escape this test: commands go in fenced shell blocks."""
    text = README.read_text(encoding="utf-8")
    outside = re.sub(r"^```.*?^```\s*$", "", text, flags=re.M | re.S)
    loose = [line for line in outside.splitlines()
             if re.match(r"^ {4,}(live2d-sync|python|bash|curl|pip)\b", line)]
    assert not loose, f"commands outside fenced blocks: {loose}"


def _depends_on(cmd: str, earlier: str) -> bool:
    """Whether ``cmd`` reads or rewrites something an earlier command writes (its -o / --out)."""
    words = [w.rstrip("/") for w in shlex.split(cmd, comments=True)]
    made = [o.rstrip("/") for o in outputs_named(earlier)]
    return any(w == o or w.startswith(o + "/") for w in words for o in made)


def test_readme_commands_run(workspace):
    """Each command not skipped by design exits 0 and writes what it names with -o / --out.

    Commands run side by side, each after the earlier ones whose outputs it names (so `plot
    speech.json` waits for the export that writes speech.json): the README's order holds
    where it matters, and the whole list takes a few seconds more than its slowest chain.
    """
    work, env = workspace
    cmds = [c for c in readme_commands() if normalised(c) not in SKIPPED_BY_DESIGN]
    assert len(cmds) >= 10

    def run(cmd: str) -> str | None:
        r = subprocess.run(["bash", "-c", cmd], cwd=work, env=env, capture_output=True, text=True, timeout=180)
        if r.returncode != 0:
            return f"$ {cmd}\nexit {r.returncode}\n{r.stderr[-2000:]}"
        missing = [o for o in outputs_named(cmd) if not (work / o).exists()]
        return f"$ {cmd}\nwrote no {', '.join(missing)}" if missing else None

    done: dict[int, Future] = {}
    with ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 2))) as pool:
        for i, cmd in enumerate(cmds):
            deps = [done[j] for j in range(i) if _depends_on(cmd, cmds[j])]

            def task(cmd=cmd, deps=deps):
                if any(d.result() for d in deps):
                    return f"$ {cmd}\nnot run: a command it depends on failed"
                return run(cmd)

            done[i] = pool.submit(task)
    failures = [f for f in (done[i].result() for i in sorted(done)) if f]
    assert not failures, "README commands failed:\n\n" + "\n\n".join(failures)


def test_readme_python_runs(workspace):
    """The README's Python example runs as written (it reads speech.wav)."""
    work, env = workspace
    for i, body in enumerate(readme_python_blocks()):
        script = work / f"readme_example_{i}.py"
        script.write_text(body, encoding="utf-8")
        r = subprocess.run([sys.executable, script.name], cwd=work, env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, f"README python block {i} failed:\n{body}\n{r.stderr[-2000:]}"
