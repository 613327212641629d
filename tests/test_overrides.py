"""--set KEY=VALUE and --scenario: parsing and typing against EnvParams' fields
and a preset's settings, the order the course is built in, and the one-line
errors. No JAX computation here (the CLI tests are in tests/test_training.py)."""

import dataclasses

import numpy as np
import pytest

import dronegates_jax as dg
from dronegates_jax.config import course
from dronegates_jax.config import overrides
from dronegates_jax.config.course import build_course
from dronegates_jax.config.overrides import SettingError, format_setting, help_text, parse_sets
from dronegates_jax.config.presets import FAST, PRESETS
from dronegates_jax.training.train_config import ConfigError, TrainConfig


def test_values_are_typed_by_the_field():
    s = parse_sets(["meas_dropout=0.5", "pattern_probs=0,0,0,0,1", "imm_transition=0.9,0.1,0.2,0.8",
                    "gate_x=4,6", "obs_mode=cv", "learning_rate=1e-3", "num_updates_per_batch=3",
                    "normalize_observations=false", "hidden=32,16", "activation=relu"], preset="fast")
    assert s.env == {"meas_dropout": 0.5, "pattern_probs": [0.0, 0.0, 0.0, 0.0, 1.0],
                     "imm_transition": [[0.9, 0.1], [0.2, 0.8]], "gate_x": [4.0, 6.0], "obs_mode": "cv"}
    assert s.preset == {"learning_rate": 1e-3, "num_updates_per_batch": 3, "normalize_observations": False,
                        "hidden": [32, 16], "activation": "relu"}
    assert type(s.preset["num_updates_per_batch"]) is int and type(s.preset["normalize_observations"]) is bool
    p = build_course("paper", s.env)
    assert p.imm_transition.shape == (2, 2) and p.imm_transition.dtype == np.float32
    np.testing.assert_array_equal(p.imm_transition, np.float32([[0.9, 0.1], [0.2, 0.8]]))
    assert p.num_gates == 2 and p.obs_mode == "cv" and float(p.meas_dropout) == 0.5


def test_a_third_filter_model_takes_its_three_by_three_transition():
    s = parse_sets(["imm_models=cv,ca,harmonic", "imm_q=1e-8,1e-5,3e-6", "imm_rates=0,0.2,0.3",
                    "imm_transition=0.9,0.05,0.05,0.1,0.8,0.1,0.1,0.1,0.8"])
    p = build_course("paper", s.env)
    assert p.imm_models == ("cv", "ca", "harmonic") and p.imm_transition.shape == (3, 3)
    np.testing.assert_array_equal(p.imm_transition[1], np.float32([0.1, 0.8, 0.1]))


def test_every_envparams_field_is_a_key():
    """Keys come from dataclasses.fields(EnvParams): each field, given its own
    default as --set writes it, parses and rebuilds the same course."""
    names = [f.name for f in dataclasses.fields(dg.EnvParams)]
    defaults = dg.EnvParams()
    items = [f"{n}={format_setting(getattr(defaults, n))}" for n in names]
    s = parse_sets(items)
    assert list(s.env) == names
    again = build_course("paper", s.env)
    assert course.differences(again) == {}


@pytest.mark.parametrize("item,needle", [
    ("meas_dropout", "write KEY=VALUE"),
    ("=0.5", "write KEY=VALUE"),
    ("meas_dropout=", "has no value"),
    ("meas_dropot=0.5", "did you mean meas_dropout?"),
    ("zzzz=1", "the keys: box_size, "),
    ("gate_radius=wide", "'wide' is not a number"),
    ("gate_radius=nan", "not a finite number"),
    ("gate_radius=0.4,0.5", "takes one number, got 2"),
    ("imm_transition=0.9,0.1,0.2", "takes a square matrix row by row"),
    ("num_updates_per_batch=2.5", "takes a whole number"),
    ("normalize_observations=maybe", "takes true or false"),
    ("hidden=64,x", "'x' is not a number"),
    ("rollout_transitions=1024", "a setting of the paper preset, not of fast"),
    ("env.learning_rate=1", "env.learning_rate: not an EnvParams field"),
    ("preset.dt=2", "preset.dt: not a setting of the fast preset"),
])
def test_bad_sets_say_what_to_write(item, needle):
    with pytest.raises(SettingError) as err:
        parse_sets([item], preset="fast")
    message = str(err.value)
    assert needle in message and "\n" not in message, message


def test_a_key_given_twice_is_refused():
    with pytest.raises(SettingError, match="given twice"):
        parse_sets(["dt=1", "dt=2"])


def test_eval_side_takes_env_fields_only():
    assert parse_sets(["meas_dropout=0.5"]).preset == {}
    with pytest.raises(SettingError, match="a training setting"):
        parse_sets(["learning_rate=1e-3"])


def test_a_key_both_claim_needs_a_prefix(monkeypatch):
    """No preset setting is an EnvParams field today; the check is generic."""
    assert not set(PRESETS["fast"]) & {f.name for f in dataclasses.fields(dg.EnvParams)}
    monkeypatch.setitem(PRESETS, "fast", {**FAST, "dt": 1.0})
    with pytest.raises(SettingError, match="both an EnvParams field and a setting of the fast preset; "
                                           "write env.dt=VALUE or preset.dt=VALUE"):
        parse_sets(["dt=2"], preset="fast")
    assert parse_sets(["env.dt=2"], preset="fast").env == {"dt": 2.0}
    assert parse_sets(["preset.dt=2"], preset="fast").preset == {"dt": 2.0}


def test_the_course_is_scenario_then_preset_env_then_set(monkeypatch):
    intercept = dg.SCENARIOS["intercept"]
    p = TrainConfig(scenario="intercept", overrides={"env": {"meas_dropout": 0.5}}).env_params()
    changed = {k: format_setting(v) for k, v in course.differences(p, intercept).items()}
    from_preset = {k: format_setting(v) for k, v in FAST["env"].items() if getattr(intercept, k) != np.float32(v)}
    assert changed == {**from_preset, "meas_dropout": "0.5"}
    # --set beats the preset's env fields, and the preset's beat the scenario's
    p = TrainConfig(overrides={"env": {"penalty_timeout": -50.0}}).env_params()
    assert float(p.penalty_timeout) == -50.0
    monkeypatch.setitem(dg.SCENARIOS, "harsh", dg.EnvParams(penalty_timeout=-7.0, meas_noise_std=0.05))
    p = TrainConfig(scenario="harsh").env_params()
    assert float(p.penalty_timeout) == FAST["env"]["penalty_timeout"] and p.meas_noise_std == np.float32(0.05)
    assert TrainConfig(scenario="harsh", preset="paper").env_params().penalty_timeout == -7.0
    assert TrainConfig(obs_mode="cv", scenario="harsh").env_params().obs_mode == "cv"


@pytest.mark.parametrize("change,needle", [
    (dict(scenario="moon"), "--scenario 'moon' is unknown; use one of paper, intercept"),
    (dict(overrides={"env": {"obs_mode": "cv"}}), "obs_mode is set by --obs-mode"),
    (dict(overrides={"env": {"meas_dropout": 1.5}}), "meas_dropout=1.5 must be in [0, 1)"),
    (dict(overrides={"env": {"nope": 1.0}}), "nope: not EnvParams fields"),
    (dict(overrides={"learning_rate": -1.0}), "learning_rate must be > 0"),
    (dict(overrides={"discounting": 1.5}), "discounting must be in (0, 1]"),
    (dict(overrides={"num_minibatches": 0}), "num_minibatches must be a whole number >= 1"),
    (dict(preset="paper", overrides={"minibatch_transitions": 0}), "minibatch_transitions must be a whole"),
    (dict(overrides={"hidden": []}), "hidden must be one or more layer widths"),
    (dict(overrides={"activation": "gelu"}), "activation 'gelu' is unknown"),
    (dict(overrides={"init": "xavier"}), "init 'xavier' is unknown"),
])
def test_the_presets_own_checks(change, needle):
    with pytest.raises(ConfigError) as err:
        TrainConfig(**change).resolved()
    assert needle in str(err.value), err.value


def test_help_lists_the_scenarios_and_keys():
    text = help_text(trains=True)
    for name in dg.SCENARIOS:
        assert f"  {name}: " in text
    assert "meas_dropout=0" in text and "learning_rate=0.001" in text and "hidden=64,64" in text
    assert "learning_rate" not in help_text(trains=False)
    assert overrides.preset_settings("paper")["rollout_transitions"] == 2048


def test_the_budget_is_the_scenarios_unless_asked():
    """No --timesteps: the scenario's default budget (intercept's own, the rest
    DEFAULT_TIMESTEPS); asked for, that number, on any scenario."""
    from dronegates_jax.cli.train import parse
    from dronegates_jax.cli.train_steps import build_config
    from dronegates_jax.config.presets import DEFAULT_TIMESTEPS, SCENARIO_TIMESTEPS
    from dronegates_jax.runtime.launch import Processes

    assert SCENARIO_TIMESTEPS["intercept"] != DEFAULT_TIMESTEPS
    procs = Processes()
    for argv, want in [([], DEFAULT_TIMESTEPS), (["--scenario", "intercept"], SCENARIO_TIMESTEPS["intercept"]),
                       (["--scenario", "intercept", "--timesteps", "5000"], 5000), (["--timesteps", "7000"], 7000)]:
        args = parse(argv)
        config, resume = build_config(args, procs, None, None)
        assert resume is None and config.timesteps == want, (argv, config.timesteps)
    assert TrainConfig(scenario="intercept").timesteps == SCENARIO_TIMESTEPS["intercept"]
    assert TrainConfig().timesteps == DEFAULT_TIMESTEPS
