"""The mutation run's targets and its report (tools/mutation.sh drives it).

``--names TARGET`` prints the mutants of TARGET (a module of TARGETS, such as
env.crossing, or all) that have no result yet, generating them first (mutmut's
own generation) when mutants/ does not hold them. ``--out FILE`` writes the report: every target
mutant's status (mutmut's exit codes), the score killed / (total -
equivalent), and each mutant that was not killed with its diff and, where it
is one, why it is equivalent (EQUIVALENT below: a change no test can see,
since the program computes the same values).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import os
import random
import re
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = ROOT / "mutants" / "dronegates_jax"

# The rewritten step's kernels (issue 31), keyed by module path relative to the
# package: the crossing search, fold, gate motion, observation, reward,
# termination and target of env/, core.step, and the filter's models, Kalman
# algebra and the IMM's update and prediction. None: every function of the
# module; reset, the sensor model and the filter's configuration are not targets.
IMM_FUNCTIONS = ("_mix", "init", "step", "estimate", "_per_axis_chain", "weighted_means", "prediction_table",
                 "predict_path", "predict")
TARGETS: dict[str, tuple[str, ...] | None] = {
    "env.geometry": None, "env.fold": None, "env.gates": None, "env.crossing": None, "env.observation": None,
    "env.reward": None, "env.termination": None, "env.target": None, "env.core": ("step",),
    "filters.models": None, "filters.kalman": None, "filters.imm": IMM_FUNCTIONS,
}


def source_file(module: str) -> Path:
    """mutants/dronegates_jax/<module as a path>.py"""
    return MUTANTS / (module.replace(".", "/") + ".py")


STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
          35: "suspicious", 36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout", 255: "timeout",
          -11: "segfault", -9: "segfault", None: "not checked"}
KILLED = {"killed", "timeout", "segfault"}  # a test failed, hung or crashed: the mutant was detected

# Reasons that several mutants share.
_FLOAT32_DEFAULT = "zeros of the default float dtype, float32 with float64 disabled (the env's setting)"
_NONE_IS_FALSE = "None is falsy like False: target() takes the same branch (the measured centre)"
_CLAMPED_INDEX = ("gates_passed <= num_gates, so the index is at most num_gates, which JAX's gather clamps to "
                  "num_gates - 1: the same gate, and after the last gate the end point is used instead")

# (module, function, the original line's text, the mutated line's text) -> why no test can tell.
EQUIVALENT: list[tuple[str, str, str, str, str]] = [
    ("env.geometry", "gate_crossing", "jnp.where(crossed, dx, 1.0)", "jnp.where(crossed, dx, 2.0)",
     "the divisor used where the segment does not cross the plane; its quotient is discarded by the outer "
     "where (any non-zero value)"),
    ("env.geometry", "gate_crossing", "jnp.where(crossed, dx, 1.0), 0.0)", "jnp.where(crossed, dx, 1.0), 1.0)",
     "the crossing fraction where the segment does not cross; passed is crossed & ..., so it never counts"),
    ("env.target", "target", "params.num_gates - 1)", "params.num_gates + 1)", _CLAMPED_INDEX),
    ("env.crossing", "crossing_prediction", "params.num_gates - 1)", "params.num_gates + 1)", _CLAMPED_INDEX),
    ("env.core", "step", "jnp.asarray(action, jnp.float32)", "jnp.asarray(action, None)",
     "with float64 disabled (the env's float32 setting, JAX's default) a float action is float32 either way, "
     "and an integer one clipped to [-1, 1] moves the drone by the same float32 amounts"),
    ("env.observation", "observation", "true=False)", "true=None)", _NONE_IS_FALSE),
    ("env.crossing", "reach_excess", "true=False)", "true=None)", _NONE_IS_FALSE),
    ("env.crossing", "paper_horizon", "true=False)", "true=None)", _NONE_IS_FALSE),
    ("env.crossing", "search_window", "true=False)", "true=None)", _NONE_IS_FALSE),
    ("env.crossing", "search_window", "target(state, params, true=False)[0]", "target(state, params, true=True)[0]",
     "only the target's x is used, params.gate_x[idx] (or end_x) whether the centre is the true or the measured"),
    ("env.crossing", "reach_excess", "target(state, params, true=False)[0]", "target(state, params, true=True)[0]",
     "only the target's x is used, params.gate_x[idx] (or end_x) whether the centre is the true or the measured"),
    ("env.fold", "remainder", "c = _SPLIT * y", "c = _SPLIT / y",
     "yh becomes y rounded to c's ulp instead of Veltkamp's 12-bit half; XLA:CPU contracts x - n yh and - n yl "
     "into FMAs, each exact or rounded once whatever the split (|x - n yh| < 2 y needs few bits), so the value is "
     "the same: no difference from the original over 2.5 M points on 9 spans (a backend without FMA could tell)"),
    ("env.crossing", "oracle_intercept", "init = (jnp.zeros((), jnp.float32)", "init = (jnp.zeros((), None)",
     _FLOAT32_DEFAULT),
    ("env.crossing", "oracle_intercept", "init = (jnp.zeros((), jnp.float32)", "init = (jnp.zeros((), )",
     _FLOAT32_DEFAULT),
    ("env.crossing", "oracle_intercept", "jnp.zeros((), jnp.float32),", "jnp.zeros((), ),", _FLOAT32_DEFAULT),
    ("filters.kalman", "reflect", "P * sign[:, None] * sign[None, :]", "P / sign[:, None] * sign[None, :]",
     "sign is +1 or -1 (a float of m's dtype), and dividing by +-1 is multiplying by it, exactly"),
    ("filters.kalman", "cholesky2", "S[..., 1, 1]", "S[..., 2, 1]",
     "S is 2 x 2 and JAX's gather clamps index 2 to 1: the same element"),
    ("filters.kalman", "cholesky2", "S[..., 1, 1]", "S[..., 1, 2]",
     "S is 2 x 2 and JAX's gather clamps index 2 to 1: the same element"),
    ("filters.kalman", "apply_F", "isinstance(f, float) and f == 1.0", "and False",
     "the shortcut skips a product by the Python float 1.0; without it f * b is b exactly"),
    ("filters.kalman", "apply_F", "f == 1.0 else", "f == 2.0 else",
     "F3 holds no Python float 2.0 (its constant entries are 0.0 and 1.0): the shortcut is never taken, and "
     "1.0 * b is b exactly"),
    ("filters.kalman", "condition_on", "axis=-1)", "axis=+1)",
     "K * resid is (6, 2) (one model, unbatched: imm.step loops over the models, vmap adds no axis inside): "
     "axis 1 is axis -1"),
    ("filters.models", "f3", "jnp.where(tiny, 1.0, x)", "jnp.where(tiny, 2.0, x)",
     "the stand-in for x where |x| < 0.01, used only by the branch jnp.where(tiny, series, ...) discards there "
     "(any value that is not 0 keeps that branch finite, its gradient too)"),
    ("filters.imm", "predict", "jnp.asarray(cfg.dt, dtype)", "jnp.asarray(cfg.dt, )",
     "k * dt is cast to dtype afterwards: a product of two float32 numbers is exact in float64, so rounding it "
     "once to float32 gives the correctly rounded float32 product, the same number"),
    ("filters.imm", "prediction_table", "jnp.broadcast_to(jnp.asarray(v, dtype), ts.shape)",
     "jnp.broadcast_to(jnp.asarray(v, ), ts.shape)",
     "each v is an array of ts's dtype or a Python 0.0 / 1.0, which asarray makes weakly typed and jnp.stack "
     "then gives the table's dtype (the other entries'): the same table, float64 enabled or not"),
    ("filters.models", "transition_matrix", "dt.dtype), jnp.eye", "None), jnp.eye",
     "F's entries are computed from dt (and the rate) and already have dt's dtype when the settings share one "
     "dtype (the float32 defaults, or float64 throughout); only mixed-dtype settings could tell"),
    ("filters.models", "model_matrices", "jnp.asarray(cfg.meas_std, F.dtype)", "jnp.asarray(cfg.meas_std, None)",
     "multiplied by an eye of F's dtype, and imm.step casts R to the filter's dtype: the same R whenever the "
     "settings share one dtype"),
    ("filters.imm", "prediction_table", "jnp.asarray(cfg.dt, dtype)", "jnp.asarray(cfg.dt, None)",
     "ts is arange(dtype) * dt, then every entry is cast to dtype (jnp.asarray(v, dtype)): the same table "
     "when dt has dtype's precision (the float32 defaults)"),
]


def mutant_functions(module: str) -> dict[str, str]:
    """mutant name -> its function's name (class methods as Class.method)."""
    path = source_file(module)
    out = {}
    for m in re.finditer(r"^\s*def (x_(\w+?)__mutmut_\d+|x\u01c1(\w+)\u01c1(\w+?)__mutmut_\d+)\(",
                         path.read_text(), re.M):
        function = m.group(2) or f"{m.group(3)}.{m.group(4)}"
        out[f"dronegates_jax.{module}.{m.group(1)}"] = function
    return out


def results() -> dict[str, int | None]:
    """mutant name -> mutmut's exit code (None: not run), over every target module."""
    codes = {}
    for module in TARGETS:
        meta = source_file(module).with_suffix(".py.meta")
        codes.update(json.loads(meta.read_text())["exit_code_by_key"] if meta.is_file() else {})
    return codes


def targets(which: str = "all") -> dict[str, tuple[str, str]]:
    """mutant name -> (module, function) of the chosen targets."""
    out = {}
    for module, functions in TARGETS.items():
        if which not in ("all", module):
            continue
        for name, function in mutant_functions(module).items():
            if functions is None or function in functions:
                out[name] = (module, function)
    return out


def sample(chosen: dict[str, tuple[str, str]], n: int) -> list[str]:
    """Up to ``n`` mutants of each module of ``chosen``, drawn at random (seed 0,
    so a later call draws the same ones); every mutant when ``n`` is 0."""
    out = []
    for module in TARGETS:
        names = sorted(k for k, (m, _) in chosen.items() if m == module)
        out += names if n <= 0 or n >= len(names) else sorted(random.Random(0).sample(names, n))
    return out


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """The 95 % Wilson interval of a proportion k / n (a sampled score's spread)."""
    if n == 0:
        return [0.0, 1.0]
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * ((p * (1 - p) + z * z / (4 * n)) / n) ** 0.5 / d
    return [round(c - h, 4), round(c + h, 4)]


def generate() -> None:
    """mutmut's own first stage (as ``mutmut run`` does it): copy the sources into
    mutants/ and write every mutant beside the original."""
    os.chdir(ROOT)
    from mutmut import __main__ as mm  # optional dependency (mutation.sh installs it); imported in the repository root

    with contextlib.redirect_stdout(sys.stderr):  # stdout is the list of names
        mm.set_mutant_under_test("mutant_generation")
        (ROOT / "mutants").mkdir(exist_ok=True)
        mm.copy_src_dir()
        mm.copy_also_copy_files()
        mm.setup_source_paths()
        mm.create_mutants(2)


def diff(name: str, module: str) -> tuple[str, str]:
    """(original line(s), mutated line(s)) of mutant ``name``."""
    source = source_file(module).read_text()
    mangled, _, _ = name.rpartition(".")[2].partition("__mutmut_")

    def body(fn_name):
        m = re.search(rf"^([ \t]*)def {re.escape(fn_name)}\(.*?(?=^\1(?:def |@|\S)|\Z)", source, re.M | re.S)
        return m.group(0).splitlines()[1:] if m else []

    orig, mutated = body(f"{mangled}__mutmut_orig"), body(name.rpartition(".")[2])
    lines = list(difflib.ndiff(orig, mutated))
    minus = [ln.strip() for ln in lines if ln.startswith("- ") and ln[2:].strip()]
    plus = [ln.strip() for ln in lines if ln.startswith("+ ") and ln[2:].strip()]
    return " / ".join(m[2:] for m in minus), " / ".join(p[2:] for p in plus)


def explain(module: str, function: str, before: str, after: str) -> str | None:
    for mod, fn, old, new, why in EQUIVALENT:
        if mod == module and fn == function and old in before and new in after:
            return why
    return None


def report(seconds: int | None, note: str | None = None) -> dict:
    chosen = targets()
    codes = results()
    rows, counts = [], {}
    per_module = {module: {"total": 0, "killed": 0, "equivalent": 0, "not_checked": 0} for module in TARGETS}
    for name, (module, function) in sorted(chosen.items()):
        status = STATUS.get(codes.get(name), "suspicious")
        counts[status] = counts.get(status, 0) + 1
        m = per_module[module]
        m["total"] += 1
        m["killed"] += status in KILLED
        m["not_checked"] += status == "not checked"
        if status in KILLED or status == "not checked":  # (not checked: outside a sample)
            continue
        before, after = diff(name, module)
        why = explain(module, function, before, after)
        m["equivalent"] += why is not None
        rows.append({"mutant": name, "function": f"{module}.{function}", "status": status, "original": before,
                     "mutated": after, "equivalent": why is not None, "why": why})
    killed = sum(counts.get(s, 0) for s in KILLED)
    equivalent = sum(r["equivalent"] for r in rows)
    checked = sum(n for s, n in counts.items() if s != "not checked")
    for m in per_module.values():
        scored = m["total"] - m["not_checked"] - m["equivalent"]
        m["score"] = round(m["killed"] / max(scored, 1), 4)
        m["score_95"] = wilson(m["killed"], scored)  # a sample's spread (exact when every mutant ran)
    return {
        "tool": f"mutmut {metadata.version('mutmut')}", "command": "bash tools/mutation.sh",
        "targets": {m: "every function" if fns is None else list(fns) for m, fns in TARGETS.items()},
        "tests": "pyproject.toml [tool.mutmut] pytest_add_cli_args_test_selection; per mutant, the tests that "
                 "reach its function, stopping at the first failure",
        "run_seconds": seconds, "note": note, "total": len(chosen), "checked": checked, "by_status": counts,
        "killed": killed, "equivalent": equivalent,
        "score": round(killed / max(checked - equivalent, 1), 4),
        "score_95": wilson(killed, checked - equivalent),
        "sampled": {m: f"{v['total'] - v['not_checked']} of {v['total']}" for m, v in per_module.items()},
        "score_definition": "killed / (checked - equivalent); killed counts timeouts and crashes",
        "per_module": per_module,
        "not_killed": rows,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--names", default=None, help="print the unrun mutants of one TARGETS module (env.crossing, ...) or all")
    ap.add_argument("--sample", type=int, default=0,
                    help="with --names: a random sample of this many mutants of each module (seed 0; 0: all)")
    ap.add_argument("--seconds", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--note", default=None, help="how the run went (sample, stops, reruns), kept in the report")
    args = ap.parse_args(argv)
    if args.names:
        if not all(source_file(m).is_file() for m in TARGETS):
            generate()
        codes = results()
        names = [n for n in sample(targets(args.names), args.sample) if codes.get(n) is None]
        print(" ".join(sorted(names)) if names else "--help")  # --help: nothing left to run
        return 0
    out = report(args.seconds, args.note)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"mutation score {100 * out['score']:.1f} % ({out['killed']} killed of {out['checked']} checked, "
          f"{out['equivalent']} equivalent, {out['total']} target mutants; {args.seconds} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
