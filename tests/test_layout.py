"""The package's layout: the public names resolve, the command lines start
without JAX, the observation slots tile the vector, the console entry points
exist, and the size checker (tools/code_limits.py) can fail."""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

import dronegates_jax as dg
from dronegates_jax import constants
from tools import code_limits

ROOT = Path(__file__).resolve().parents[1]


def test_the_public_contract_resolves():
    """The names other code depends on (DESIGN's contract), from the top of the package."""
    from dronegates_jax import imm, scripted

    for name in ("reset", "step", "EnvParams", "EnvState", "SCENARIOS", "load_run", "evaluate", "PATTERNS",
                 "OBS_MODES", "OBS_SIZE", "OUTCOMES", "ACTION_SIZE", "PAPER_FILTER"):
        assert getattr(dg, name) is not None, name
    for name in ("IMMConfig", "IMMState", "init", "step", "predict", "model_matrices"):
        assert callable(getattr(imm, name)), name
    assert callable(scripted.steer_to_prediction)
    assert dg.env.step is dg.step and dg.env.reset is dg.reset
    assert dg.OBS_MODES == constants.OBS_MODES and dg.PATTERNS == constants.PATTERNS
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        dg.nothing_here  # noqa: B018


@pytest.mark.parametrize("module", ["dronegates_jax.cli", "dronegates_jax.cli.train", "dronegates_jax.cli.eval",
                                    "dronegates_jax.constants"])
def test_a_command_line_starts_without_jax(module):
    """The command lines set XLA_FLAGS before JAX's first import: importing
    them (or the constants their flags are checked against) must not import it."""
    code = f"import sys, {module}; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", out


def test_the_observation_slots_tile_the_vector():
    """Every index 0..OBS_SIZE-1 belongs to exactly one named slot, in order."""
    covered = []
    for slot in constants.OBS_SLOTS.values():
        covered += list(range(*slot.indices(constants.OBS_SIZE))) if isinstance(slot, slice) else [slot]
    assert covered == list(range(constants.OBS_SIZE))


def test_the_console_entry_points_name_callables():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"dronegates-train", "dronegates-eval"}
    for target in scripts.values():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), target


def test_the_size_checker_fails_on_each_limit(tmp_path):
    """A module over the limit, a long function, one with too many parameters
    and an unexplained import inside a function are each reported; the same
    code within bounds (the import explained) is not."""
    long_body = "\n".join(f"    x{i} = {i}" for i in range(code_limits.MAX_FUNCTION_LINES))
    params = ", ".join(f"a{i}" for i in range(code_limits.MAX_PARAMETERS + 1))
    bad = textwrap.dedent("""\
        def long():
        {body}


        def many({params}):
            return 0


        def late():
            import json
            return json
        """).format(body=long_body, params=params)
    bad += "\n" * (code_limits.MAX_MODULE_LINES - bad.count("\n") + 1)
    (tmp_path / "tools").mkdir()
    (tmp_path / "tools" / "bad.py").write_text(bad)
    found = code_limits.scan(tmp_path)
    assert [w for _, w in found["module"]] == ["tools/bad.py"]
    assert [w.split(" ")[0] for _, w in found["function"]] == ["tools/bad.py:long"]
    assert [w.split(" ")[0] for _, w in found["parameters"]] == ["tools/bad.py:many"]
    assert [line for line, _ in found["import"]] == [bad.splitlines().index("    import json") + 1]
    good = "def short(a, b):\n    return a + b\n\n\ndef late():\n    import json  # only when asked: start-up time\n"
    (tmp_path / "tools" / "bad.py").write_text(good)
    assert not any(code_limits.scan(tmp_path).values())
