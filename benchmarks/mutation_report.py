"""The mutation run's targets and its report (benchmarks/mutation.sh drives it).

``--names TARGET`` prints the mutants of TARGET (geometry, imm, env or all)
that have no result yet, generating them first (mutmut's own generation) when
mutants/ does not hold them. ``--out FILE`` writes the report: every target
mutant's status (mutmut's exit codes), the score killed / (total -
equivalent), and each mutant that was not killed with its diff and, where it
is one, why it is equivalent (EQUIVALENT below: a change no test can see,
since the program computes the same values).
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = ROOT / "mutants" / "dronegates_jax"

# The reward / termination / observation functions of env.py (and the crossing
# time the observation carries); reset, the sensor model and the filter's
# configuration are not targets.
ENV_FUNCTIONS = ("step", "observation", "_target", "_lateral_potential", "_active_target_x", "lateral_shortfall",
                 "paper_horizon", "reach_excess", "intercept", "_oracle_intercept", "_crossing_prediction")
TARGETS = {"geometry": None, "imm": None, "env": ENV_FUNCTIONS}  # None: every function of the module

STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
          35: "suspicious", 36: "timeout", 24: "timeout", -24: "timeout", 152: "timeout", 255: "timeout",
          -11: "segfault", -9: "segfault", None: "not checked"}
KILLED = {"killed", "timeout", "segfault"}  # a test failed, hung or crashed: the mutant was detected

# (module, function, the original line's text, the mutated line's text) -> why no test can tell.
EQUIVALENT: list[tuple[str, str, str, str, str]] = [
    ("geometry", "gate_crossing", "jnp.where(crossed, dx, 1.0)", "jnp.where(crossed, dx, 2.0)",
     "the divisor used where the segment does not cross the plane; its quotient is discarded by the outer "
     "where (any non-zero value)"),
    ("geometry", "gate_crossing", "jnp.where(crossed, dx, 1.0), 0.0)", "jnp.where(crossed, dx, 1.0), 1.0)",
     "the crossing fraction where the segment does not cross; passed is crossed & ..., so it never counts"),
]


def mutant_functions(module: str) -> dict[str, str]:
    """mutant name -> its function's name (class methods as Class.method)."""
    path = MUTANTS / f"{module}.py"
    out = {}
    for m in re.finditer(r"^\s*def (x_(\w+?)__mutmut_\d+|x\u01c1(\w+)\u01c1(\w+?)__mutmut_\d+)\(",
                         path.read_text(), re.M):
        function = m.group(2) or f"{m.group(3)}.{m.group(4)}"
        out[f"dronegates_jax.{module}.{m.group(1)}"] = function
    return out


def results(module: str) -> dict[str, int | None]:
    meta = MUTANTS / f"{module}.py.meta"
    return json.loads(meta.read_text())["exit_code_by_key"] if meta.is_file() else {}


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


def generate() -> None:
    """mutmut's own first stage (as ``mutmut run`` does it): copy the sources into
    mutants/ and write every mutant beside the original."""
    import contextlib
    import os

    os.chdir(ROOT)
    from mutmut import __main__ as mm

    with contextlib.redirect_stdout(sys.stderr):  # stdout is the list of names
        mm.set_mutant_under_test("mutant_generation")
        (ROOT / "mutants").mkdir(exist_ok=True)
        mm.copy_src_dir()
        mm.copy_also_copy_files()
        mm.setup_source_paths()
        mm.create_mutants(2)


def diff(name: str, module: str) -> tuple[str, str]:
    """(original line(s), mutated line(s)) of mutant ``name``."""
    source = (MUTANTS / f"{module}.py").read_text()
    mangled, _, _ = name.rpartition(".")[2].partition("__mutmut_")

    def body(fn_name):
        m = re.search(rf"^(\s*)def {re.escape(fn_name)}\(.*?(?=^\1(?:def |@|\S)|\Z)", source, re.M | re.S)
        return m.group(0).splitlines()[1:] if m else []

    orig, mutated = body(f"{mangled}__mutmut_orig"), body(name.rpartition(".")[2])
    minus = [ln.strip() for ln in difflib.ndiff(orig, mutated) if ln.startswith("- ")]
    plus = [ln.strip() for ln in difflib.ndiff(orig, mutated) if ln.startswith("+ ")]
    return " / ".join(m[2:] for m in minus), " / ".join(p[2:] for p in plus)


def explain(module: str, function: str, before: str, after: str) -> str | None:
    for mod, fn, old, new, why in EQUIVALENT:
        if mod == module and fn == function and old in before and new in after:
            return why
    return None


def report(seconds: int | None) -> dict:
    chosen = targets()
    codes = {}
    for module in TARGETS:
        codes.update(results(module))
    rows, counts = [], {}
    for name, (module, function) in sorted(chosen.items()):
        status = STATUS.get(codes.get(name), "suspicious")
        counts[status] = counts.get(status, 0) + 1
        if status in KILLED:
            continue
        before, after = diff(name, module)
        why = explain(module, function, before, after)
        rows.append({"mutant": name, "function": f"{module}.{function}", "status": status, "original": before,
                     "mutated": after, "equivalent": why is not None, "why": why})
    killed = sum(counts.get(s, 0) for s in KILLED)
    equivalent = sum(r["equivalent"] for r in rows)
    checked = sum(n for s, n in counts.items() if s != "not checked")
    per_module = {}
    for name, (module, _) in chosen.items():
        st = STATUS.get(codes.get(name), "suspicious")
        m = per_module.setdefault(module, {"total": 0, "killed": 0, "equivalent": 0, "not_checked": 0})
        m["total"] += 1
        m["killed"] += st in KILLED
        m["not_checked"] += st == "not checked"
    for r in rows:
        per_module[r["function"].split(".")[0]]["equivalent"] += r["equivalent"]
    for m in per_module.values():
        m["score"] = round(m["killed"] / max(m["total"] - m["not_checked"] - m["equivalent"], 1), 4)
    from importlib import metadata

    return {
        "tool": f"mutmut {metadata.version('mutmut')}", "command": "bash benchmarks/mutation.sh",
        "targets": {"geometry": "every function", "imm": "every function", "env": list(ENV_FUNCTIONS)},
        "tests": "pyproject.toml [tool.mutmut] pytest_add_cli_args_test_selection; per mutant, the tests that "
                 "reach its function, stopping at the first failure",
        "run_seconds": seconds, "total": len(chosen), "checked": checked, "by_status": counts,
        "killed": killed, "equivalent": equivalent,
        "score": round(killed / max(checked - equivalent, 1), 4),
        "score_definition": "killed / (checked - equivalent); killed counts timeouts and crashes",
        "per_module": per_module,
        "not_killed": rows,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--names", default=None, help="print the unrun mutants of geometry, imm, env or all")
    ap.add_argument("--seconds", type=int, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.names:
        if not (MUTANTS / "env.py").is_file():
            generate()
        codes = {}
        for module in TARGETS:
            codes.update(results(module))
        names = [n for n in targets(args.names) if codes.get(n) is None]
        print(" ".join(sorted(names)) if names else "--help")  # --help: nothing left to run
        return 0
    out = report(args.seconds)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"mutation score {100 * out['score']:.1f} % ({out['killed']} killed of {out['checked']} checked, "
          f"{out['equivalent']} equivalent, {out['total']} target mutants; {args.seconds} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
