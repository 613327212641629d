#!/usr/bin/env bash
# Mutation run (issues 19, 31): mutmut over the step's kernels, the crossing
# search, fold, gate motion, observation, reward, termination and target of
# env/ and core.step, and the filter's models, Kalman algebra and the IMM's
# update and prediction (tools/mutation_report.py's TARGETS), against the
# tests that reach them (tests/test_geometry.py, test_imm.py, test_env.py,
# test_trajectory.py, test_gates.py, test_oracles_gates.py,
# test_oracles_step.py: pyproject's [tool.mutmut]). Writes
# tools/results/mutation.json: every mutant's status, the score killed /
# (total - equivalent) with its 95 % interval, overall and per module, the run
# time, and each mutant not killed with its diff and why it is equivalent (or
# that it is not).
#
#   bash tools/mutation.sh                # the whole run (many hours on 2 busy cores)
#   bash tools/mutation.sh env.crossing   # one TARGETS module, or all
#   MUTATION_CHILDREN=4 bash tools/mutation.sh   # parallel workers (default: the cores)
#   MUTATION_SAMPLE=30 bash tools/mutation.sh    # a random 30 mutants a module (seed 0)
#
# The whole run is ~2,840 mutants (env.gates ~790, env.crossing ~530,
# filters.imm ~430, the others 25-250 each). A sample estimates the score
# (mutation.json gives its 95 % interval); the not-killed mutants it lists are
# those of the sample.
#
# Resumable: a mutant with a result in mutants/ is not run again; delete
# mutants/ (or set MUTATION_FRESH=1) to start over. mutmut is installed into
# the active environment when it is not there at the pinned version (a
# test-only tool: CI does not need it).
#
# How mutmut 3 runs here: it copies dronegates_jax/ into mutants/ with every
# function behind a trampoline that calls the mutant named by
# MUTANT_UNDER_TEST; a first pass records which tests reach which function
# (tests/conftest.py clears JAX's caches before each test in that pass, or a
# function jitted by an earlier test would be served compiled and never
# reached); then each mutant runs, in a process forked from a server that has
# collected the tests but started no JAX backend (forking a started XLA
# client is unsafe), only the tests that reach its function, stopping at the
# first failure. All of them share one persistent compilation cache
# (DRONEGATES_TESTS_CACHE), so a program a mutant does not change is compiled once.
set -euo pipefail
cd "$(dirname "$0")/.."
MUTMUT_VERSION=3.8.1
PY=${PYTHON:-python}
if ! "$PY" -m pip show mutmut 2>/dev/null | grep -qx "Version: $MUTMUT_VERSION"; then
    "$PY" -m pip install --quiet "mutmut==$MUTMUT_VERSION"
fi
if [ "${MUTATION_FRESH:-0}" = 1 ]; then rm -rf mutants; fi
export DRONEGATES_TESTS_CACHE=${DRONEGATES_TESTS_CACHE:-$PWD/mutants/.jax-cache}
export TF_CPP_MIN_LOG_LEVEL=3
mkdir -p mutants tools/results
start=$(date +%s)
# the mutants to run: those of the targets (tools/mutation_report.py
# --names) that have no result yet
"$PY" -m mutmut run --max-children "${MUTATION_CHILDREN:-$(nproc)}" \
    $("$PY" tools/mutation_report.py --names "${1:-all}" --sample "${MUTATION_SAMPLE:-0}") || true
end=$(date +%s)
"$PY" tools/mutation_report.py --seconds $((end - start)) --out tools/results/mutation.json ${MUTATION_NOTE:+--note "$MUTATION_NOTE"}
