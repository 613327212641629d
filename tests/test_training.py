"""Training: a reduced run must learn, the run folder round-trips through
load_run exactly, an interruption leaves a loadable checkpoint, and train.py
rejects bad flags with one line and exit status 2."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.policy.networks import make_policy_fn
from dronegates_jax.storage.run_folder import RunError, load_run, params_template
from dronegates_jax.training.run import (PROBE_EPISODES, ConfigError, TrainConfig, evaluate_params, make_evaluator,
                                     train)
from dronegates_jax.evaluation.rollout import summarize

from conftest import CACHE, SMALL, XLA_DEFAULTS, jit_reset_batch, load_cli, make_run, one_error_line

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(trained_run):
    """The session's shared run (conftest.trained_run): SMALL, trained once."""
    return trained_run


@pytest.mark.slow  # trains the shared run
def test_reduced_run_learns(trained):
    out, result = trained
    s = result.summary
    # The untrained policy already steers at the predicted crossing point in space
    # and in time (the aim prior and the pace): measured 62.5 % success. Training
    # must add well beyond that.
    untrained = make_evaluator(result.spec, 512, 200)
    base = summarize(untrained(params_template(result.spec), result.env_params, jax.random.PRNGKey(1)))
    assert base["success_rate"] < 0.75
    # measured 0.801 against 0.625 (0.887 with the step before its speed-up, which rounds otherwise in training)
    assert s["success_rate"] >= base["success_rate"] + 0.15, (s, base)
    # and it earns more of eq. 6 per episode (the untrained policy: 14.5); which gates a
    # 100k-step policy loses on the way depends on the seed's run, so gates are not asserted
    assert s["mean_return"] >= base["mean_return"] + 20.0, (s, base)
    assert s["env_steps"] >= SMALL["timesteps"] and not s["interrupted"]


@pytest.mark.slow  # trains the shared run
def test_the_trained_policy_flies_the_course_in_a_plain_loop(trained):
    """The reduced default training checked from outside the trainer and
    evaluation.py: load_run's policy through the core reset/step in a Python
    loop over steps (test_default_training_flies_the_course does the same for the full default run).
    The untrained policy's success on this course: 62.5 % (test above)."""
    out, result = trained
    run = load_run(out)
    n, params = 256, run.env_params

    @jax.jit
    def step(keys, state, obs):
        return jax.vmap(dg.step, in_axes=(0, 0, 0, None))(keys, state, run.policy(obs), params)

    key = jax.random.PRNGKey(2024)
    obs, state = jit_reset_batch(jax.random.split(key, n), params)
    done, success = np.zeros(n, bool), np.zeros(n, bool)
    for _ in range(int(params.max_steps)):
        key, k = jax.random.split(key)
        obs, state, _, d, info = step(jax.random.split(k, n), state, obs)
        success |= ~done & np.asarray(info["success"], bool)
        done |= np.asarray(d, bool)
        if done.all():
            break
    assert done.all()
    assert success.mean() >= 0.625 + 0.15, success.mean()  # well above the untrained policy (test above)
    assert abs(success.mean() - result.summary["success_rate"]) < 0.08


@pytest.mark.slow  # trains the shared run
def test_run_folder_contents(trained):
    out, result = trained
    for name in ["config.json", "policy.msgpack", "trainer_state.msgpack", "metrics.csv", "summary.json",
                 "training_curve.png"]:
        assert (out / name).is_file(), name
    assert len(list((out / "snapshots").glob("step_*.msgpack"))) >= 2
    summary = json.loads((out / "summary.json").read_text())
    assert 0.0 <= summary["success_rate"] <= 1.0
    for key in ["reward_per_action", "mean_episode_length", "env_steps", "wall_seconds", "compile_seconds"]:
        assert key in summary
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("env_steps,wall_seconds,episode_reward")
    steps = [int(r.split(",")[0]) for r in rows[1:]]
    assert steps == sorted(steps) and steps[-1] == summary["env_steps"]
    assert not any(p.suffix == ".pkl" for p in out.rglob("*"))


@pytest.mark.slow  # trains the shared run
def test_load_run_reproduces_the_trained_policy_exactly(trained):
    out, result = trained
    run = load_run(out)
    obs, _ = jit_reset_batch(jax.random.split(jax.random.PRNGKey(3), 64), run.env_params)
    for a, b in zip(jax.tree.leaves(run.params), jax.tree.leaves(result.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # bit for bit
    expect = jax.jit(make_policy_fn(result.spec, result.params))(obs)
    np.testing.assert_array_equal(np.asarray(jax.jit(run.policy)(obs)), np.asarray(expect))
    # a single observation, eagerly (XLA may differ in the last bit from the jitted batch)
    np.testing.assert_allclose(np.asarray(run.policy(obs[0])), np.asarray(expect[0]), atol=1e-6)
    assert np.all(np.abs(np.asarray(expect)) <= 1.0)
    assert run.env_params.obs_mode == "imm" and float(run.env_params.penalty_timeout) == -100.0
    # Independent of the trainer: the loaded policy through the core env on fresh
    # episodes gives the same success rate as summary.json (same keys, same episodes).
    final = make_evaluator(run.config["spec"], PROBE_EPISODES, 200)
    again = evaluate_params(final, run.params, run.env_params, jax.random.PRNGKey(10_000 + SMALL["seed"]),
                            SMALL["eval_episodes"])
    assert again["success_rate"] == result.summary["success_rate"]
    assert again["episodes"] == result.summary["episodes"] == SMALL["eval_episodes"]


@pytest.mark.slow  # compiles at XLA's defaults
def test_compiler_options_change_no_bit_of_init_and_the_evaluator(trained):
    """train() compiles the programs that step the envs with CPU_COMPILER_OPTIONS
    (cheaper compiles). The initialisation must compute what XLA's defaults
    compute, bit for bit, and the evaluator the same episodes: every outcome,
    length and gate bit for bit, the returns to float32 rounding (since the
    intercept crossing time, the shaping term's sum rounds differently in its
    last bit; the reset and PPO's collect step round some env results
    differently too: benchmarks/bench_compile.py)."""
    from dronegates_jax.wrappers.brax_env import DroneGatesEnv
    from dronegates_jax.runtime.program_cache import ProgramCache
    from dronegates_jax.training.run import CPU_COMPILER_OPTIONS, make_loop

    _, result = trained
    spec, env_params = result.spec, result.env_params
    key = jax.random.PRNGKey(7)
    plain = make_evaluator(spec, 32, 200, compiler_options=XLA_DEFAULTS)(result.params, env_params, key)
    fast = make_evaluator(spec, 32, 200, compiler_options=CPU_COMPILER_OPTIONS)(result.params, env_params, key)
    bits = lambda x: np.asarray(x).tobytes()  # noqa: E731  (NaN == NaN when the bits are)
    assert set(plain) == set(fast)
    for k in plain:
        if k == "return":  # the trained reward, shaping included
            np.testing.assert_allclose(np.asarray(fast[k]), np.asarray(plain[k]), rtol=1e-6, atol=1e-4)
        else:
            assert bits(plain[k]) == bits(fast[k]), k
    env = DroneGatesEnv(env_params)

    def first(**kw):
        return make_loop(spec, env, 256, 1, 1, 100_000, **kw)._first(jax.random.PRNGKey(1))

    a = first(programs=ProgramCache(None), description={}, compiler_options=XLA_DEFAULTS)
    b = first(programs=ProgramCache(None), description={}, compiler_options=CPU_COMPILER_OPTIONS)
    assert all(bits(u) == bits(v) for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.slow  # trains the shared run
def test_snapshots_load_in_order(trained):
    out, _ = trained
    snaps = load_run(out).snapshots()
    steps = [s for s, _ in snaps]
    assert steps == sorted(steps) and len(steps) >= 2
    obs = jnp.zeros((2, dg.OBS_SIZE))
    assert snaps[0][1](obs).shape == (2, 3)


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory, trained):
    """SMALL stopped by Ctrl-C (a KeyboardInterrupt from the progress callback)
    at its second epoch boundary."""
    out = tmp_path_factory.mktemp("interrupted")
    calls = []

    def stop_at_second_epoch(p):
        calls.append(p.env_steps)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(TrainConfig(**SMALL), out, progress=stop_at_second_epoch, compile_cache=CACHE)
    return out, calls


@pytest.mark.slow  # trains
def test_interrupted_run_leaves_a_loadable_checkpoint(interrupted):
    out, calls = interrupted
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["env_steps"] == calls[-1]
    run = load_run(out)
    assert run.policy(jnp.zeros(dg.OBS_SIZE)).shape == (3,)


@pytest.mark.slow  # trains
def test_resume_finishes_the_run_an_uninterrupted_one_would_have(trained, interrupted, tmp_path):
    import shutil

    from dronegates_jax.training.run import resume_point

    out, result = trained
    copy = tmp_path / "copy"
    shutil.copytree(interrupted[0], copy)
    config, point = resume_point(copy)
    assert point.env_steps == interrupted[1][-1] and point.trainer_state is not None
    remaining = result.summary["env_steps"] - point.env_steps
    res = train(dataclasses.replace(config, timesteps=remaining), copy, compile_cache=CACHE, resume=point)
    # optimiser moments, normaliser, envs mid-episode and key all restored: the same bytes
    assert (copy / "policy.msgpack").read_bytes() == (out / "policy.msgpack").read_bytes()
    assert (copy / "trainer_state.msgpack").read_bytes() == (out / "trainer_state.msgpack").read_bytes()
    assert sorted(p.name for p in (copy / "snapshots").iterdir()) == sorted(p.name for p in (out / "snapshots").iterdir())
    assert metric_columns(copy) == metric_columns(out)
    s = res.summary
    assert s["success_rate"] == result.summary["success_rate"] and s["env_steps"] == result.summary["env_steps"]
    cont = json.loads((copy / "config.json").read_text())["continuations"]
    assert s["continuations"] == cont and len(cont) == 1
    assert cont[0]["from_env_steps"] == point.env_steps and cont[0]["optimizer_state"] == "restored"


@pytest.mark.slow  # trains
def test_resume_without_trainer_state_restores_parameters(trained, tmp_path):
    """A run folder without trainer_state.msgpack (an older version's) resumes
    from policy.msgpack: parameters and normaliser, fresh optimiser and envs."""
    import shutil

    from dronegates_jax.training.run import resume_point

    out, result = trained
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "trainer_state.msgpack").unlink()
    config, point = resume_point(copy)
    assert point.env_steps == result.summary["env_steps"] and point.trainer_state is None
    before = (copy / "policy.msgpack").read_bytes()
    res = train(dataclasses.replace(config, timesteps=20_000), copy, compile_cache=CACHE, resume=point)
    s = res.summary
    assert s["env_steps"] > point.env_steps and s["continuations"][0]["optimizer_state"].startswith("reinitialised")
    rows = (copy / "metrics.csv").read_text().strip().splitlines()[1:]
    steps = [int(r.split(",")[0]) for r in rows]
    assert steps == sorted(steps) and steps[-1] == s["env_steps"]
    assert (copy / "policy.msgpack").read_bytes() != before  # it trained on
    # It started from the checkpoint, not from scratch: its first new evaluation is far above untrained.
    first_new = [r for r in rows if int(r.split(",")[0]) > point.env_steps][0]
    assert float(first_new.split(",")[6]) >= 0.2  # success_rate column
    load_run(copy)
    # the trainer state it wrote counts every step of the run, so a further resume starts at its end
    _, again = resume_point(copy)
    assert again.trainer_state is not None and again.env_steps == s["env_steps"] and len(again.rows) == len(rows)


@pytest.mark.slow  # trains the shared run
def test_a_trainer_state_that_does_not_fit_leaves_the_run_as_it_was(trained, tmp_path):
    import shutil

    from dronegates_jax.training.run import resume_point

    out, _ = trained
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    config, point = resume_point(copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir() if p.is_file()}
    with pytest.raises(RunError, match="has shape"):  # 256 envs saved, 512 asked for
        train(dataclasses.replace(config, num_envs=512, timesteps=20_000), copy, compile_cache=CACHE, resume=point)
    assert {p.name: p.read_bytes() for p in copy.iterdir() if p.is_file()} == before


@pytest.mark.parametrize("change,needle", [
    (dict(num_envs=0), "--num-envs must be a positive"),
    (dict(num_envs=100), "minibatches"),
    (dict(timesteps=-5), "--timesteps must be a positive"),
    (dict(obs_mode="kalman"), "--obs-mode 'kalman' is unknown"),
    (dict(preset="slow"), "--preset 'slow' is unknown"),
    (dict(num_envs=1000, preset="paper"), "power of two"),
    (dict(num_envs=24, devices=2), "envs per device"),
])
def test_config_errors(change, needle):
    with pytest.raises(ConfigError, match=needle):
        TrainConfig(**change).resolved()


def metric_columns(folder):
    """metrics.csv without its wall-clock columns."""
    rows = (folder / "metrics.csv").read_text().splitlines()
    keep = [i for i, c in enumerate(rows[0].split(",")) if c not in ("wall_seconds", "steps_per_s")]
    return [[r.split(",")[i] for i in keep] for r in rows]


def train_cli_error(capsys, *args) -> str:
    """train.py's main() in this process on ``args``: it must exit 2 with one
    line ``error: ...``, which is returned (conftest.one_error_line)."""
    return one_error_line(capsys, lambda: load_cli("train").main([str(a) for a in args]))


def run_cli(*args, cwd=ROOT, script="train.py"):
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


@pytest.mark.parametrize("args,needle", [
    (["--set", "gate_radius=wide"], "--set gate_radius: 'wide' is not a number"),
    (["--set", "drone_speed_mult=1,2"], "--set drone_speed_mult takes one number, got 2"),
    (["--set", "imm_transition=0.9,0.1"], "--set imm_transition takes a square matrix"),
    (["--set", "pattern_probs=0,0,1"], "pattern_probs must have shape (5,), got (3,)"),
    (["--set", "meas_dropout=1.5"], "meas_dropout=1.5 must be in [0, 1)"),
    (["--set", "learning_rate=-1"], "learning_rate must be > 0"),
    (["--set", "num_updates_per_batch=2.5"], "takes a whole number"),
    (["--set", "obs_mode=cv"], "obs_mode is set by --obs-mode"),
    (["--preset", "paper", "--set", "unroll_length=4"], "a setting of the fast and residual presets, not of paper"),
    (["--gate-speed-mult", "2", "--set", "gate_speed_mult=3"], "give it once"),
    (["--resume", "runs/none", "--set", "dt=2"], "--resume keeps the run's own course and settings; drop --set"),
])
def test_train_cli_bad_sets_exit_2_with_one_line(args, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")  # prepare_jax_env sets it; restored afterwards
    out = [] if "--resume" in args else ["--out", str(tmp_path / "r")]
    line = train_cli_error(capsys, *args, *out)
    assert needle in line, line


def test_train_cli_refuses_a_key_the_preset_and_envparams_both_claim(tmp_path, capsys, monkeypatch):
    """No such key exists today (tests/test_overrides.py checks); a preset given one shows the check."""
    from dronegates_jax.config.presets import FAST, PRESETS

    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    monkeypatch.setitem(PRESETS, "fast", {**FAST, "max_steps": 100})
    line = train_cli_error(capsys, "--set", "max_steps=150", "--out", tmp_path / "r")
    assert "both an EnvParams field and a setting of the fast preset; write env.max_steps=VALUE" in line


@pytest.mark.slow  # a whole train.py run
def test_train_cli_set_and_scenario_reach_the_run(tmp_path, monkeypatch):
    """A small run with --scenario, an env --set, preset --sets and a speed flag:
    config.json records them, the env it trained on has them (in the
    documented order: scenario, the preset's env fields, --set), and its
    network is the width --set asked for."""
    from dronegates_jax.config.course import build_course
    from dronegates_jax.config.presets import FAST
    from dronegates_jax.training.run import resume_point

    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    out = tmp_path / "run"
    code = load_cli("train").main(["--scenario", "intercept", "--set", "meas_dropout=0.5", "--set", "hidden=16,16",
                                   "--set", "learning_rate=6e-4", "--gate-speed-mult", "5", "--num-envs", "32",
                                   "--timesteps", "160", "--epochs", "1", "--episodes", "32", "--cache", "off",
                                   "--out", str(out)])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["scenario"] == "intercept"
    assert config["train"]["overrides"] == {"hidden": [16, 16], "learning_rate": 6e-4,
                                            "env": {"meas_dropout": 0.5, "gate_speed_mult": 5.0}}
    assert config["spec"]["learning_rate"] == 6e-4 and config["spec"]["hidden"] == [16, 16]
    run = load_run(out)
    expect = build_course("intercept", FAST["env"], {"meas_dropout": 0.5, "gate_speed_mult": 5.0})
    assert dg.course.differences(run.env_params, expect) == {}
    assert float(run.env_params.gate_speed_mult) == 5.0 and float(run.env_params.penalty_timeout) == -100.0
    assert np.shape(run.params[1]["params"]["hidden_0"]["kernel"]) == (dg.OBS_SIZE, 16)
    # a resume trains on the course config.json records, even if the scenario changes meanwhile
    monkeypatch.setitem(dg.SCENARIOS, "intercept", dg.EnvParams(gate_speed_mult=2.0))
    again, point = resume_point(out)
    assert again.scenario == "intercept" and dg.course.differences(point.env_params, expect) == {}


@pytest.mark.slow  # a whole eval.py run of the shared run
def test_eval_cli_set_and_scenario_change_the_recorded_course(trained, tmp_path, monkeypatch):
    out, result = trained
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    cli = load_cli("eval")
    assert cli.main(["--run", str(out), "--out", str(tmp_path), "--episodes", "64", "--scenario", "intercept",
                     "--set", "meas_dropout=0.5"]) == 0
    changed = json.loads((tmp_path / "eval.json").read_text())
    assert changed["course"] == {"scenario": "intercept", "set": {"meas_dropout": 0.5}}
    assert changed["speeds"]["gate_speed_mult"] == float(dg.SCENARIOS["intercept"].gate_speed_mult)
    # eval.py without them: the run's own course at nominal speeds (the same key and episodes)
    plain = dg.evaluate(load_run(out).policy, result.env_params, jax.random.PRNGKey(0), 64)
    assert (plain["success_rate"], plain["mean_episode_length"]) != (changed["success_rate"],
                                                                     changed["mean_episode_length"])
    assert cli.main(["--run", str(out), "--out", str(tmp_path), "--episodes", "16", "--sweep", "speed",
                     "--drone-mults", "1", "--gate-mults", "2", "--set", "pattern_probs=0,0,0,0,1"]) == 0
    sweep = json.loads((tmp_path / "sweep_speed.json").read_text())
    assert sweep["course"] == {"scenario": None, "set": {"pattern_probs": [0.0, 0.0, 0.0, 0.0, 1.0]}}


@pytest.mark.parametrize("args,needle", [
    (["--set", "learning_rate=1e-3"], "a training setting (train.py --set)"),
    (["--set", "meas_dropout=2"], "meas_dropout=2.0 must be in [0, 1)"),
    (["--sweep", "speed", "--set", "gate_speed_mult=2"], "--sweep speed sets gate_speed_mult in every cell"),
    (["--figures", "--scenario", "intercept"], "--figures draws the run's own course"),
])
def test_eval_cli_bad_sets_exit_2_with_one_line(args, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    run = make_run(tmp_path / "run")
    line = one_error_line(capsys, lambda: load_cli("eval").main(["--run", str(run), "--out", str(tmp_path),
                                                                 *args]))
    assert needle in line, line


def test_eval_cli_unknown_scenario_from_outside(tmp_path):
    res = run_cli("--run", str(make_run(tmp_path / "run")), "--out", str(tmp_path), "--scenario", "moon", script="eval.py")
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("error: --scenario 'moon' is unknown; use one of ")
    assert all(name in lines[0] for name in dg.SCENARIOS)


@pytest.mark.parametrize("args,needle", [
    (["--num-envs", "0"], "--num-envs must be a positive integer"),
    (["--timesteps", "-100"], "--timesteps must be a positive integer"),
    (["--num-envs", "100"], "cannot be split"),
    (["--obs-mode", "kalman"], "--obs-mode 'kalman' is unknown"),
    (["--preset", "turbo"], "--preset 'turbo' is unknown"),
    (["--devices", "64"], "--devices 64"),
    (["--set", "meas_dropout"], "--set 'meas_dropout': write KEY=VALUE"),
    (["--set", "meas_dropot=0.5"], "did you mean meas_dropout?"),
    (["--scenario", "moon"], "--scenario 'moon' is unknown; use one of paper"),
])
def test_train_cli_bad_flags_exit_2_with_one_line(args, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    line = train_cli_error(capsys, *args, "--out", tmp_path / "r")
    assert needle in line, line


def test_train_cli_bad_flag_from_outside(tmp_path):
    """The same contract from a fresh process: exit 2, one line, no traceback
    (and the device check made before JAX starts, which only a fresh process reaches)."""
    res = run_cli("--devices", "64", "--out", str(tmp_path / "r"))
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --devices 64 asks for more devices than this CPU-only host"), \
        res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow  # trains
def test_same_seed_and_flags_give_identical_parameters_and_metrics(trained, tmp_path):
    """Also through the program cache: the shared run compiled and stored its
    five programs (init, reset, collect, learn, evaluator) in the session's
    cache; a second run of the same settings loads them instead of tracing
    them, and gives the same bytes."""
    out, result = trained
    assert result.summary["programs"] == {"loaded": 0, "compiled": 5}
    stored = sorted(p.name for p in (CACHE / "programs").glob("*.bin"))
    again = tmp_path / "loads"
    res = train(TrainConfig(**SMALL), again, compile_cache=CACHE)
    assert res.summary["programs"] == {"loaded": 5, "compiled": 0}
    assert (again / "policy.msgpack").read_bytes() == (out / "policy.msgpack").read_bytes()
    assert (again / "trainer_state.msgpack").read_bytes() == (out / "trainer_state.msgpack").read_bytes()
    assert metric_columns(again) == metric_columns(out)
    a, b = (json.loads((f / "summary.json").read_text()) for f in (out, again))
    assert a["success_rate"] == b["success_rate"] and a["mean_return"] == b["mean_return"]
    assert sorted(p.name for p in (CACHE / "programs").glob("*.bin")) == stored  # nothing new stored


@pytest.mark.slow  # needs the shared run's folder
def test_train_cli_resume_errors(tmp_path, trained, capsys, monkeypatch):
    out, _ = trained
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    assert "not a run folder" in train_cli_error(capsys, "--resume", tmp_path / "nothing")
    assert "drop --out" in train_cli_error(capsys, "--resume", out, "--out", tmp_path / "elsewhere")
    assert "already holds files" in train_cli_error(capsys, "--out", out)
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "trainer_state.msgpack").write_bytes(b"\x00truncated")
    assert "not a readable trainer state" in train_cli_error(capsys, "--resume", copy, "--timesteps", "1000")


@pytest.mark.slow
def test_default_training_flies_the_course(tmp_path):
    """The README's main job (train.py on defaults: preset fast, the network
    alone, 800k steps, 1,024 envs, IMM),
    checked through load_run and the core reset/step in a plain loop over steps,
    not through evaluation.py."""
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--out", str(out)], capture_output=True,
                         text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(out)
    n, params = 1024, run.env_params
    vstep = jax.jit(jax.vmap(dg.step, in_axes=(0, 0, 0, None)))
    key = jax.random.PRNGKey(2024)
    obs, state = jax.jit(jax.vmap(dg.reset, in_axes=(0, None)))(jax.random.split(key, n), params)
    done, success = np.zeros(n, bool), np.zeros(n, bool)
    for _ in range(int(params.max_steps)):
        key, k = jax.random.split(key)
        obs, state, _, d, info = vstep(jax.random.split(k, n), state, run.policy(obs), params)
        success |= ~done & np.asarray(info["success"], bool)
        done |= np.asarray(d, bool)
    assert done.all()
    assert success.mean() >= 0.8, success.mean()  # 5 seeds: see benchmarks/results/bench_train.json
    assert abs(success.mean() - run.summary["success_rate"]) < 0.05
