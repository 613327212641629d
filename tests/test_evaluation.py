"""Evaluation: policies with known outcomes, the speed sweep (one compile for
the grid), and eval.py's outputs and one-line errors."""

import json
import pickle
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax import evaluation
from dronegates_jax.io import write_json
from dronegates_jax.scripted import steer_to_prediction
from dronegates_jax.run_folder import env_params_to_json, params_template, params_to_bytes
from dronegates_jax.training import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def fly_up(obs):
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), obs.shape[:-1] + (3,))


def test_policy_that_leaves_the_box_never_succeeds():
    out = dg.evaluate(fly_up, dg.EnvParams(), jax.random.PRNGKey(0), 256)
    assert out["success_rate"] == 0.0 and out["ended_boundary"] == 1.0
    assert out["mean_episode_length"] <= 31  # z <= 3 m at 0.1 m/s
    assert out["success_rate_std"] == 0.0 and out["episodes"] == 256
    # reward per action by hand: -100 once, -0.65 per step, no forward term (moving up)
    expected = np.mean([(-100 - 0.65 * n) / n for n in range(1, 31)])
    assert -100 < out["reward_per_action"] < expected / 2  # dominated by the crash


def test_scripted_controller_to_the_gates_succeeds():
    params = dg.EnvParams()
    out = dg.evaluate(lambda o: steer_to_prediction(o, params), params, jax.random.PRNGKey(1), 512)
    assert out["success_rate"] > 0.95 and out["ended_success"] == out["success_rate"]
    assert out["mean_gates_passed"] > 2.9
    assert 0.0 < out["pred_error_m"] < 0.3
    assert set(out) >= {"reward_per_action_std", "mean_return", "feasible_rate", "ended_missed_gate"}


def test_sweep_compiles_once_for_the_whole_grid():
    params = dg.EnvParams()
    traces = []

    def policy(obs):
        traces.append(obs.shape)  # runs once per trace, not per call
        return steer_to_prediction(obs, params)

    rows = evaluation.sweep_speed(policy, params, jax.random.PRNGKey(2), [0.5, 1.0, 3.0], [1.0, 4.0],
                                  num_episodes=64, chunk=4)  # 6 cells in 2 calls, the last one padded
    assert len(traces) == 1
    assert [(r["drone_speed_mult"], r["gate_speed_mult"]) for r in rows] == [
        (0.5, 1.0), (1.0, 1.0), (3.0, 1.0), (0.5, 4.0), (1.0, 4.0), (3.0, 4.0)]
    by = {(r["drone_speed_mult"], r["gate_speed_mult"]): r for r in rows}
    assert by[(1.0, 1.0)]["success_rate"] > 0.9
    assert by[(1.0, 4.0)]["success_rate"] < by[(1.0, 1.0)]["success_rate"]  # faster gates are harder
    # each cell equals a separate evaluation of those speeds with the same key
    cell_keys = jax.random.split(jax.random.PRNGKey(2), 6)
    alone = evaluation.evaluate(policy, params.replace(drone_speed_mult=3.0, gate_speed_mult=4.0), cell_keys[5], 64)
    assert alone["success_rate"] == by[(3.0, 4.0)]["success_rate"]


# --- eval.py --------------------------------------------------------------------------


def make_run(folder: Path, hidden=None) -> Path:
    """A valid, untrained run folder (what train.py writes, minus the training)."""
    spec = TrainConfig().resolved()
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "config.json", {"train": {}, "spec": {**spec, "hidden": list(spec["hidden"])},
                                        "env_params": env_params_to_json(dg.EnvParams())})
    pspec = dict(spec, hidden=tuple(hidden)) if hidden else spec
    (folder / "policy.msgpack").write_bytes(params_to_bytes(params_template(pspec)))
    return folder


def eval_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "eval.py"), *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def assert_one_line_error(res, needle):
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_eval_cli_sweep_writes_csv_json_png(tmp_path):
    run = make_run(tmp_path / "run")
    res = eval_cli("--run", str(run), "--sweep", "speed", "--drone-mults", "1", "2", "--gate-mults", "1", "3",
                   "--episodes", "32")
    assert res.returncode == 0, res.stderr
    lines = (run / "sweep_speed.csv").read_text().strip().splitlines()
    assert lines[0].startswith("drone_speed_mult,gate_speed_mult,success_rate,success_std")
    assert len(lines) == 1 + 4
    data = json.loads((run / "sweep_speed.json").read_text())
    assert len(data["cells"]) == 4 and data["episodes_per_cell"] == 32
    assert (run / "sweep_speed.png").stat().st_size > 10_000


def test_eval_cli_default_is_the_newest_run(tmp_path):
    runs = tmp_path / "runs"
    make_run(runs / "old")
    newest = make_run(runs / "new")
    res = eval_cli("--runs-dir", str(runs), "--episodes", "32")
    assert res.returncode == 0, res.stderr
    out = json.loads((newest / "eval.json").read_text())
    assert out["runs"] == [str(newest)] and out["episodes"] == 32 and "success_rate_std" in out
    assert not (runs / "old" / "eval.json").exists()


@pytest.mark.parametrize("case,needle", [
    ("no_runs", "no runs yet"),
    ("missing_params", "policy.msgpack is missing"),
    ("corrupt_params", "not a readable msgpack"),
    ("pickle_params", "policy.msgpack"),
    ("wrong_shapes", "has shape"),
    ("corrupt_config", "not a valid run config"),
])
def test_eval_cli_bad_run_folders(tmp_path, case, needle):
    run = tmp_path / "runs" / "r"
    if case == "no_runs":
        (tmp_path / "runs").mkdir()
        res = eval_cli("--runs-dir", str(tmp_path / "runs"))
        return assert_one_line_error(res, needle)
    make_run(run, hidden=(32, 32) if case == "wrong_shapes" else None)
    if case == "missing_params":
        (run / "policy.msgpack").unlink()
    if case == "corrupt_params":
        data = (run / "policy.msgpack").read_bytes()
        (run / "policy.msgpack").write_bytes(data[: len(data) // 3])
    if case == "pickle_params":
        (run / "policy.msgpack").write_bytes(pickle.dumps({"policy": np.zeros(3)}))
    if case == "corrupt_config":
        (run / "config.json").write_text("{not json")
    assert_one_line_error(eval_cli("--run", str(run)), needle)


@pytest.mark.parametrize("args,needle", [
    (["--sweep", "wind"], "--sweep 'wind' is unknown"),
    (["--sweep", "speed", "--drone-mults"], "--drone-mults needs at least one"),
    (["--sweep", "speed", "--gate-mults", "1", "-2"], "must be > 0"),
    (["--episodes", "0"], "--episodes must be a positive"),
])
def test_eval_cli_bad_flags(tmp_path, args, needle):
    run = make_run(tmp_path / "r")
    assert_one_line_error(eval_cli("--run", str(run), *args), needle)


def test_eval_cli_unwritable_out(tmp_path):
    run = make_run(tmp_path / "r")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert_one_line_error(eval_cli("--run", str(run), "--out", str(blocker / "sub")), "is not writable")
