"""Evaluation: policies with known outcomes, the speed sweep (one compile for
the grid), and eval.py's outputs and one-line errors."""

import json
import pickle
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.evaluation import rollout as evaluation
from dronegates_jax.evaluation import sweep
from dronegates_jax.evaluation.programs import make_sweep_program
from dronegates_jax.policy.networks import make_policy_fn
from dronegates_jax.runtime.program_cache import ProgramCache
from dronegates_jax.evaluation.scripted import steer_to_prediction
from dronegates_jax.storage.run_folder import params_template

from conftest import load_cli, make_run, one_error_line, static_params

ROOT = Path(__file__).resolve().parents[1]


def fly_up(obs):
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), obs.shape[:-1] + (3,))


def test_policy_that_leaves_the_box_never_succeeds():
    out = dg.evaluate(fly_up, dg.EnvParams(), jax.random.PRNGKey(0), 256)
    assert out["success_rate"] == 0.0 and out["ended_boundary"] == 1.0
    assert out["mean_episode_length"] <= 31  # z <= 3 m at 0.1 m/s
    assert out["success_rate_std"] == 0.0 and out["episodes"] == 256


def test_flying_up_earns_exactly_its_hand_computed_reward():
    """Static gates: every episode's return by hand from its start. Flying up
    crashes through the ceiling on the first step above z = 3 m (n steps, -100
    once, -0.65 a step) and earns the forward term (0.5) on each step that ends
    closer to a gate above it: while the gate's centre is more than 0.05 m
    (half a step) above the drone."""
    params = static_params()
    key = jax.random.PRNGKey(0)
    rec = jax.jit(evaluation.rollout, static_argnums=(0, 3, 4, 5))(fly_up, params, key, 256, 200, True)
    out = evaluation.summarize_batches(rec, 8)
    z0 = np.asarray(rec["start_pos"][:, 2], np.float64)
    gate_z = np.asarray(rec["start_gates"][:, 0, 1], np.float64)
    n = np.floor((3.0 - z0) / 0.1) + 1
    m = np.array([np.sum(gz - (z + 0.1 * np.arange(k)) > 0.05) for z, gz, k in zip(z0, gate_z, n)])
    assert m.min() == 0 and m.max() > 5  # gates below and above the start
    ret = -100.0 - 0.65 * n + 0.5 * m
    np.testing.assert_allclose(np.asarray(rec["return"]), ret, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(rec["length"]), n)
    assert out["reward_per_action"] == pytest.approx(np.mean(ret / n), abs=1e-5)
    assert out["mean_return"] == pytest.approx(np.mean(ret), abs=1e-3)
    assert out["mean_episode_length"] == pytest.approx(n.mean())
    # the recorded trace: (T, N) per step, live until the crash, positions 0.1 m higher a step
    t = rec["trace"]
    assert t["pos"].shape == (200, 256, 3) and t["action"].shape == (200, 256, 3)
    live = np.asarray(t["live"])
    np.testing.assert_array_equal(live.sum(0), n)
    steps = np.arange(1, 201)[:, None]
    z = np.asarray(t["pos"][..., 2], np.float64)
    np.testing.assert_allclose(np.where(live, z, 0), np.where(live, z0 + 0.1 * steps, 0), atol=1e-4)
    np.testing.assert_allclose(np.asarray(t["reward"]).sum(0), ret, atol=1e-3)  # frozen after the end: 0
    np.testing.assert_allclose(np.asarray(t["gates"]), np.broadcast_to(rec["start_gates"], t["gates"].shape))
    np.testing.assert_array_equal(np.asarray(t["gates_passed"]), 0)


def test_summarize_batches_spreads_by_hand():
    # 9 episodes in 4 batches of 2 (the 9th counts in the means only)
    success = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    length = np.array([10, 20, 30, 40, 50, 60, 70, 80, 90], np.float32)
    results = {"success": success, "outcome": np.where(success, 1, 2), "return": length, "return_eq6": length * 2,
               "length": length, "gates_passed": np.full(9, 3), "feasible": np.ones(9, bool),
               "pred_error": np.zeros(9)}
    out = evaluation.summarize_batches(results, 4)
    assert out["episodes"] == 9 and out["batches"] == 4
    assert out["success_rate"] == pytest.approx(6 / 9)
    assert out["success_rate_std"] == pytest.approx(np.std([1.0, 0.0, 0.5, 1.0]))
    assert out["mean_episode_length_std"] == pytest.approx(np.std([15, 35, 55, 75]))
    assert out["reward_per_action"] == pytest.approx(2.0) and out["reward_per_action_std"] == 0.0
    assert out["ended_boundary_std"] == pytest.approx(np.std([0.0, 1.0, 0.5, 0.0]))
    assert evaluation.summarize_batches(results, 50)["batches"] == 9  # at most one episode a batch


@pytest.mark.slow  # flies whole episodes
def test_scripted_controller_to_the_gates_succeeds():
    params = dg.EnvParams()
    out = dg.evaluate(lambda o: steer_to_prediction(o, params), params, jax.random.PRNGKey(1), 256)
    assert out["success_rate"] > 0.95
    # every episode ended within max_steps, in exactly one way
    ended = [out[f"ended_{name}"] for name in dg.env.OUTCOMES[1:]]
    assert sum(ended) == pytest.approx(1.0) and out["ended_success"] == max(ended)
    assert out["mean_gates_passed"] > 2.9
    assert 0.0 < out["pred_error_m"] < 0.3
    assert set(out) >= {"reward_per_action_std", "mean_return", "feasible_rate", "ended_missed_gate"}


@pytest.mark.slow  # a sweep of six cells
def test_sweep_compiles_once_for_the_whole_grid():
    params = dg.EnvParams()
    traces = []

    def policy(obs):
        traces.append(obs.shape)  # runs once per trace, not per call
        return steer_to_prediction(obs, params)

    ticks = []
    rows = evaluation.sweep_speed(policy, params, jax.random.PRNGKey(2), [0.5, 1.0, 3.0], [1.0, 4.0],
                                  # 6 cells in 2 calls, the last one padded
                                  evaluation.SweepOptions(num_episodes=64, chunk=4),
                                  progress=lambda *a: ticks.append(a))
    assert len(traces) == 1
    # progress in cells, with the success of the cells done so far (the padding not counted);
    # chunks go column by column: the first holds drone x0.5 and x1.0 at both gate speeds
    rates = [r["success_rate"] for r in rows]
    assert [t[:2] for t in ticks] == [(4, 6), (6, 6)]
    first = [r["success_rate"] for r in rows if r["drone_speed_mult"] < 3.0]
    np.testing.assert_allclose([t[2] for t in ticks], [np.mean(first), np.mean(rates)], rtol=1e-6)
    assert [(r["drone_speed_mult"], r["gate_speed_mult"]) for r in rows] == [
        (0.5, 1.0), (1.0, 1.0), (3.0, 1.0), (0.5, 4.0), (1.0, 4.0), (3.0, 4.0)]
    by = {(r["drone_speed_mult"], r["gate_speed_mult"]): r for r in rows}
    assert by[(1.0, 1.0)]["success_rate"] > 0.9
    assert by[(1.0, 4.0)]["success_rate"] < by[(1.0, 1.0)]["success_rate"]  # faster gates are harder
    # each cell equals a separate evaluation of those speeds with the same key
    cell_keys = jax.random.split(jax.random.PRNGKey(2), 6)
    alone = evaluation.evaluate(policy, params.replace(drone_speed_mult=3.0, gate_speed_mult=4.0), cell_keys[5], 64)
    assert alone["success_rate"] == by[(3.0, 4.0)]["success_rate"]


@pytest.mark.slow  # uses the shared trained run
def test_policies_of_one_network_share_one_compile(loaded_run):
    """A run's policy is a pytree of its parameters (make_policy_fn): evaluating or sweeping
    another run of the same network reuses the compiled rollout, and gives what
    the same policy gives as a plain callable (compiled for it alone)."""
    spec = loaded_run.config["spec"]
    trained, untrained = loaded_run.policy, make_policy_fn(spec, params_template(spec))
    params, key = loaded_run.env_params, jax.random.PRNGKey(4)
    before = evaluation._rollout_of_policy_arg._cache_size()
    a, b = (dg.evaluate(pol, params, key, 24) for pol in (trained, untrained))  # 24: no other test's count
    assert evaluation._rollout_of_policy_arg._cache_size() == before + 1
    assert a != b
    # every outcome the same; sums of floats (returns, errors) to float32 rounding, since
    # the plain callable's program has the parameters folded in as constants (and the
    # trained run's normaliser divides by them; the untrained one's is the identity)
    plain = dg.evaluate(lambda obs: trained(obs), params, key, 24)
    assert set(plain) == set(a)
    for k, v in a.items():
        exact = k.startswith(("success", "ended_", "mean_gates", "mean_episode_length", "episodes"))
        assert plain[k] == (v if exact else pytest.approx(v, rel=1e-5, abs=1e-6)), k
    # the speed sweep alike: one compile for both runs, each cell what evaluate gives it
    before = sweep._sweep_of_policy_arg._cache_size()
    rows = [evaluation.sweep_speed(pol, params, key, [2.0], [1.0], evaluation.SweepOptions(num_episodes=24))
            for pol in (trained, untrained)]
    assert sweep._sweep_of_policy_arg._cache_size() == before + 1
    cell = params.replace(drone_speed_mult=2.0, gate_speed_mult=1.0)
    for pol, (row,) in zip((trained, untrained), rows):
        alone = dg.evaluate(pol, cell, jax.random.split(key, 1)[0], 24)
        assert (row["success_rate"], row["mean_return"]) == (alone["success_rate"], alone["mean_return"])
    assert rows[0] != rows[1]


@pytest.mark.slow  # uses the shared trained run
def test_a_stored_sweep_program_gives_the_same_rows_and_loads_instead_of_compiling(loaded_run, tmp_path):
    """eval.py's sweep compiles its chunk program through a ProgramCache: the
    rows are the policy's own sweep's, and a second cache on the folder loads it."""
    spec, params, key = loaded_run.config["spec"], loaded_run.env_params, jax.random.PRNGKey(4)
    # the grid and episodes of the test above: its sweep program serves this one's reference
    options = evaluation.SweepOptions(num_episodes=24)
    want = evaluation.sweep_speed(loaded_run.policy, params, key, [2.0], [1.0], options)
    for stored in (False, True):
        programs = ProgramCache(tmp_path)
        program = make_sweep_program(spec, loaded_run.policy, 24, programs, params)
        rows = evaluation.sweep_speed(loaded_run.policy, params, key, [2.0], [1.0], options, program=program)
        assert (programs.hits, programs.misses) == ((1, 0) if stored else (0, 1))
        np.testing.assert_equal(rows, want)  # every figure exactly (NaN pred_error_m equal to NaN)


# --- eval.py --------------------------------------------------------------------------


def eval_cli(*args, cwd=ROOT):
    """eval.py from outside, in a fresh process."""
    return subprocess.run([sys.executable, str(ROOT / "eval.py"), *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture
def eval_main(monkeypatch):
    """eval.py's main() in this process (its prepare_jax_env changes os.environ: restored)."""
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    return lambda *args: load_cli("eval").main([str(a) for a in args])


def assert_one_line_error(res, needle):
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow  # a whole sweep through eval.py
def test_eval_cli_sweep_writes_csv_json_png(tmp_path, eval_main):
    run = make_run(tmp_path / "run")
    assert eval_main("--run", run, "--sweep", "speed", "--drone-mults", "1", "2", "--gate-mults", "1", "3",
                     "--episodes", "32") == 0
    lines = (run / "sweep_speed.csv").read_text().strip().splitlines()
    assert lines[0].startswith("drone_speed_mult,gate_speed_mult,success_rate,success_std")
    assert len(lines) == 1 + 4
    data = json.loads((run / "sweep_speed.json").read_text())
    assert len(data["cells"]) == 4 and data["episodes_per_cell"] == 32
    assert (run / "sweep_speed.png").stat().st_size > 10_000


@pytest.mark.slow  # a whole eval.py run
def test_eval_cli_default_is_the_newest_run(tmp_path, eval_main):
    runs = tmp_path / "runs"
    make_run(runs / "old")
    newest = make_run(runs / "new")
    assert eval_main("--runs-dir", runs, "--episodes", "32") == 0
    out = json.loads((newest / "eval.json").read_text())
    assert out["runs"] == [str(newest)] and out["episodes"] == 32 and "success_rate_std" in out
    assert not (runs / "old" / "eval.json").exists()


@pytest.mark.slow  # uses the shared trained run
def test_eval_cli_across_runs(tmp_path, eval_main, trained_run):
    """--run a b c: each run evaluated on the same episodes, then the mean and
    the std across runs (not over episode batches)."""
    untrained = make_run(tmp_path / "untrained")
    import shutil

    twin = tmp_path / "twin"
    shutil.copytree(untrained, twin)
    assert eval_main("--run", trained_run[0], untrained, twin, "--out", tmp_path, "--episodes", "64") == 0
    out = json.loads((tmp_path / "eval.json").read_text())
    per = out["per_run"]
    assert out["runs"] == [str(trained_run[0]), str(untrained), str(twin)] and len(per) == 3
    assert out["spread"] == "across runs" and out["episodes"] == 3 * 64 and out["episodes_per_run"] == 64
    assert per[1] == per[2]  # the same policy on the same episodes
    rates = [r["success_rate"] for r in per]
    assert rates[0] > rates[1]  # trained against untrained: the spread is real
    assert out["success_rate"] == pytest.approx(np.mean(rates))
    assert out["success_rate_std"] == pytest.approx(np.std(rates))
    assert out["mean_episode_length_std"] == pytest.approx(np.std([r["mean_episode_length"] for r in per]))
    # per run: what evaluate gives for that run alone, with the same key
    alone = dg.evaluate(dg.load_run(untrained).policy, dg.load_run(untrained).env_params, jax.random.PRNGKey(0), 64)
    assert per[1]["success_rate"] == alone["success_rate"] and per[1]["mean_return"] == alone["mean_return"]


@pytest.mark.slow  # draws every figure of a run
def test_figures_from_a_real_run(trained_run, tmp_path):
    from dronegates_jax.evaluation import figures

    import shutil

    run = tmp_path / "run"  # the shared run with its last snapshot only (each costs a compile)
    shutil.copytree(trained_run[0], run)
    snapshots = sorted((run / "snapshots").glob("step_*.msgpack"), key=lambda p: int(p.stem.split("_")[1]))
    for p in snapshots[:-1]:
        p.unlink()
    paths = figures.write_all(dg.load_run(run), tmp_path / "figures")
    names = sorted(p.name for p in paths)
    assert names == ["episode.gif", "fig4_imm_error.png", "fig5_training_curve.png", "fig6_trajectories_3d.png",
                     "fig7_snapshots.png", "fig8_actions.png"]
    for p in paths:
        data = p.read_bytes()
        assert len(data) > 5_000, p
        assert data[:8] == b"\x89PNG\r\n\x1a\n" if p.suffix == ".png" else data[:6] == b"GIF89a", p


# --- load_run's one-line errors -------------------------------------------------------


def write_config(run: Path, change) -> None:
    config = json.loads((run / "config.json").read_text())
    change(config)
    (run / "config.json").write_text(json.dumps(config))


def test_load_run_errors_name_what_is_wrong(tmp_path):
    from flax import serialization

    from dronegates_jax.storage.run_folder import RunError, load_run

    with pytest.raises(RunError, match="does not exist"):
        load_run(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="config.json is missing"):
        load_run(tmp_path / "empty")
    cases = {
        "no_spec": (lambda c: c.pop("spec"), "is not a valid run config"),
        "no_env": (lambda c: c.pop("env_params"), "is not a valid run config"),
        "invalid_env": (lambda c: c["env_params"].update(gate_radius=0.0),
                        "config.json: EnvParams: gate_radius must be > 0"),
        "unknown_env": (lambda c: c["env_params"].update(warp_drive=1.0),
                        "has unknown env parameters ['warp_drive']; it comes from another version"),
    }
    for name, (change, needle) in cases.items():
        run = make_run(tmp_path / name)
        write_config(run, change)
        with pytest.raises(RunError, match=re.escape(needle)):
            load_run(run)
    run = make_run(tmp_path / "params")
    good = (run / "policy.msgpack").read_bytes()
    raw = serialization.msgpack_restore(good)
    wrong_keys = {"policy": raw["policy"], "value": raw["value"], "norm": raw["normalizer"]}
    params_cases = [
        (serialization.msgpack_serialize(wrong_keys), "does not hold (normalizer, policy, value) parameters"),
        (serialization.msgpack_serialize([1, 2, 3]), "does not hold (normalizer, policy, value) parameters"),
        (pickle.dumps({"policy": np.zeros(3)}), "not a readable msgpack parameter file (ExtraData)"),
    ]
    layer = sorted(raw["value"]["params"])[-1]
    del raw["value"]["params"][layer]
    params_cases.append((serialization.msgpack_serialize(raw), f"does not match config.json's network (missing "
                                                               f"['/value/params/{layer}/"))
    for data, needle in params_cases:
        (run / "policy.msgpack").write_bytes(data)
        with pytest.raises(RunError, match=re.escape(needle)):
            load_run(run)
    # summary.json is optional: a corrupt one loads the run without it
    (run / "policy.msgpack").write_bytes(good)
    (run / "summary.json").write_text('{"success_rate": 0.5')
    assert load_run(run).summary is None
    (run / "summary.json").write_text('{"success_rate": 0.5}')
    assert load_run(run).summary == {"success_rate": 0.5}


@pytest.mark.parametrize("case,needle", [
    ("no_runs", "no runs yet"),
    ("missing_params", "policy.msgpack is missing"),
    ("corrupt_params", "not a readable msgpack"),
    ("pickle_params", "not a readable msgpack parameter file (ExtraData)"),
    ("wrong_shapes", "has shape"),
    ("corrupt_config", "not a valid run config"),
])
def test_eval_cli_bad_run_folders(tmp_path, case, needle, capsys, eval_main):
    run = tmp_path / "runs" / "r"
    if case == "no_runs":
        (tmp_path / "runs").mkdir()
        line = one_error_line(capsys, lambda: eval_main("--runs-dir", tmp_path / "runs"))
        assert needle in line, line
        return
    make_run(run, hidden=(16, 16) if case == "wrong_shapes" else None)  # the default network is 32x32
    if case == "missing_params":
        (run / "policy.msgpack").unlink()
    if case == "corrupt_params":
        data = (run / "policy.msgpack").read_bytes()
        (run / "policy.msgpack").write_bytes(data[: len(data) // 3])
    if case == "pickle_params":
        (run / "policy.msgpack").write_bytes(pickle.dumps({"policy": np.zeros(3)}))
    if case == "corrupt_config":
        (run / "config.json").write_text("{not json")
    line = one_error_line(capsys, lambda: eval_main("--run", run))
    assert needle in line, line


@pytest.mark.parametrize("args,needle", [
    (["--sweep", "wind"], "--sweep 'wind' is unknown"),
    (["--sweep", "speed", "--drone-mults"], "--drone-mults needs at least one"),
    (["--sweep", "speed", "--gate-mults", "1", "-2"], "must be > 0"),
    (["--episodes", "0"], "--episodes must be a positive"),
])
def test_eval_cli_bad_flags(tmp_path, args, needle, capsys, eval_main):
    run = make_run(tmp_path / "r")
    line = one_error_line(capsys, lambda: eval_main("--run", run, *args))
    assert needle in line, line


def test_eval_cli_unwritable_out(tmp_path, capsys, eval_main):
    run = make_run(tmp_path / "r")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    line = one_error_line(capsys, lambda: eval_main("--run", run, "--out", blocker / "sub"))
    assert "is not writable" in line, line


@pytest.mark.slow  # eval.py in fresh processes
def test_eval_cli_errors_from_outside(tmp_path):
    """From a fresh process: exit 2, one line, no traceback (an unwritable --out, a corrupt run)."""
    run = make_run(tmp_path / "r")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert_one_line_error(eval_cli("--run", str(run), "--out", str(blocker / "sub")), "is not writable")
    (run / "policy.msgpack").write_bytes(b"\x00" * 7)
    assert_one_line_error(eval_cli("--run", str(run)), "not a readable msgpack")


def test_progress_line_names_its_unit_and_shows_only_the_metrics_it_has(capsys):
    from dronegates_jax.training.checkpoints import Progress
    from dronegates_jax.cli.common import progress_printer

    progress_printer("sweep", unit="cells")(Progress(6, 36, 1.0, {"success_rate": 0.5}))
    progress_printer("train")(Progress(1000, 4000, 1.0, {"success_rate": 0.25, "episode_reward": 12.5}))
    progress_printer("train")(Progress(0, 4000, 0.0, {}))
    sweep, train, empty = capsys.readouterr().err.strip().splitlines()
    assert "  16.7%         6 cells | success  50.0% | " in sweep and "reward" not in sweep
    assert "  25.0%     1,000 steps | success  25.0% reward    12.5 | " in train
    assert "0 steps | " in empty and "success" not in empty

