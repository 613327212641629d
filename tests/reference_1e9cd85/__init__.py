"""A frozen copy of the env step at commit 1e9cd85 (env.py, gates.py, imm.py,
unchanged but for their imports), the reference the rewritten step is tested
against (tests/test_step_reference.py) and timed against in spirit
(benchmarks/bench_env.py --baseline measures the commit itself). Never edit:
it is what "the same semantics" means."""
