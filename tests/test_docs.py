"""Every fenced ``python`` and ``bash`` block of README.md and docs/*.md runs.

The blocks of one page run in order, in one scratch folder shared by that
page (a block may use the run folder an earlier block wrote), with the
repository's scripts linked in (train.py, eval.py, benchmarks/, studies/,
tools/). On a small budget: every ``train.py`` / ``dronegates-train`` command
gets ``BUDGET["train"]`` appended (argparse keeps the last value of a flag) and
every ``eval.py`` / ``dronegates-eval`` command ``BUDGET["eval"]``. Lines that
set up the machine rather than use the project (creating or activating a
virtualenv, ``pip install``, running pytest: CI's own steps) are skipped.
A block fenced as ``text`` or ``console`` is output or a file listing, not run.
A block that needs an optional dependency this environment lacks (the gymnax
or bench extra) is left out and the page reported as skipped; CI installs them.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from conftest import CACHE

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINKED = ("train.py", "eval.py", "benchmarks", "studies", "tools", "pyproject.toml")
BUDGET = {"train": "--timesteps 8192 --num-envs 64 --episodes 32 --epochs 1",
          "eval": "--episodes 16"}
SKIPPED = re.compile(r"^\s*(python3? -m venv|\. \S*activate|source \S*activate|(python3? -m )?pip install"
                     r"|python3? -m pytest|pytest)\b")
OPTIONAL = {"gymnax": "gymnax", "rejax": "gymnax", "stable_baselines3": "bench", "torch": "bench",
            "gymnasium": "gym", "make_gymnax": "gymnax"}
"""What a block may need beyond the core install (a name it imports or calls -> the extra)."""
_FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.M | re.S)
_TRAIN = re.compile(r"((?:python3? )?(?:\S*/)?train\.py|dronegates-train)([^\n&|;]*)")
_EVAL = re.compile(r"((?:python3? )?(?:\S*/)?eval\.py|dronegates-eval)([^\n&|;]*)")


def blocks(page: Path) -> list[tuple[str, str]]:
    """The (language, source) of each python / bash block of ``page``, in order."""
    return [(lang, body) for lang, body in _FENCE.findall(page.read_text()) if lang in ("python", "bash")]


def missing(body: str) -> list[str]:
    """The optional dependencies a block uses that are not installed here."""
    used = set(re.findall(r"^\s*(?:import|from)\s+(\w+)", body, re.M)) | set(re.findall(r"\b(make_gymnax)\b", body))
    return sorted({OPTIONAL[n] for n in used if n in OPTIONAL
                   and importlib.util.find_spec("gymnax" if n == "make_gymnax" else n) is None})


def _budget(kind: str):
    def add(m: re.Match) -> str:
        return m.group(0) if "--help" in m.group(2) else f"{m.group(1)}{m.group(2).rstrip()} {BUDGET[kind]} "
    return add


def on_budget(command: str) -> str:
    """A bash block with the set-up commands dropped and the budget flags appended."""
    out = []
    for line in command.replace("\\\n", " ").splitlines():  # continuation lines joined
        parts = [p.strip() for p in line.split("&&")]
        if all(SKIPPED.match(p) for p in parts):
            continue
        line = " && ".join("true" if SKIPPED.match(p) else p for p in parts)
        line = _EVAL.sub(_budget("eval"), _TRAIN.sub(_budget("train"), line))
        out.append(line)
    return "\n".join(out)


def _page_ids():
    return [p.relative_to(ROOT).as_posix() for p in PAGES]


def test_the_budget_rewrite():
    """Set-up lines go, the budget is appended to each command (and wins: it
    comes last), and other lines are left alone."""
    src = ("pip install -e .\n. .venv/bin/activate && python train.py --timesteps 3000000 --out runs/a\n"
           "python eval.py --run runs/a --sweep speed & python train.py --help\nls runs/a\n"
           "python train.py \\\n  --seed 1")
    got = on_budget(src).splitlines()
    assert got[0] == f"true && python train.py --timesteps 3000000 --out runs/a {BUDGET['train']} "
    assert got[1] == f"python eval.py --run runs/a --sweep speed {BUDGET['eval']} & python train.py --help"
    assert got[2] == "ls runs/a"
    assert got[3] == f"python train.py    --seed 1 {BUDGET['train']} "
    assert all(lang in ("python", "bash") for page in PAGES for lang, _ in blocks(page))


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=_page_ids())
def test_every_block_of_the_page_runs(page):
    todo = blocks(page)
    if not todo:
        pytest.skip(f"{page.name} has no python or bash block")
    with tempfile.TemporaryDirectory(prefix="docs-") as work:
        work = Path(work)
        for name in LINKED:
            (work / name).symlink_to(ROOT / name)
        # `python` in a block is this interpreter (its virtualenv's bin/ first on PATH)
        path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
        env = {**os.environ, "DRONEGATES_JAX_CACHE": str(CACHE), "PYTHONPATH": str(ROOT), "PATH": path}
        left_out = []
        for i, (lang, body) in enumerate(todo):
            needs = missing(body)
            if needs:
                left_out.append(f"block {i + 1} (needs the {', '.join(needs)} extra)")
                continue
            cmd = ["bash", "-euo", "pipefail", "-c", on_budget(body)] if lang == "bash" else [sys.executable, "-c", body]
            res = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
            assert res.returncode == 0, (f"{page.name} block {i + 1} ({lang}) failed:\n{body}\n--- stderr:\n"
                                         f"{res.stderr[-3000:]}\n--- stdout:\n{res.stdout[-1500:]}")
        if left_out:
            pytest.skip(f"{page.name}: every other block ran; left out {'; '.join(left_out)}")
