"""dronegates_jax: a pure-JAX drone course of moving gates, an IMM gate
predictor, and a Brax PPO trainer (Marino & Guglieri, Aerospace 2024).

    import jax, dronegates_jax as dg
    params = dg.EnvParams()
    obs, state = dg.reset(jax.random.PRNGKey(0), params)
    obs, state, reward, done, info = dg.step(key, state, action, params)

Attributes load on first use, so ``import dronegates_jax.cli`` (what the
command lines import first) does not import JAX: they can still set XLA_FLAGS.
"""

import importlib

ACTION_SIZE = 3

_ATTRS = {
    "EnvParams": "dronegates_jax.params", "OBS_MODES": "dronegates_jax.params", "PATTERNS": "dronegates_jax.params",
    "EnvState": "dronegates_jax.env", "reset": "dronegates_jax.env", "step": "dronegates_jax.env",
    "OBS_SIZE": "dronegates_jax.env", "OUTCOMES": "dronegates_jax.env", "PAPER_FILTER": "dronegates_jax.scenarios",
    "SCENARIOS": "dronegates_jax.scenarios",
    "load_run": "dronegates_jax.run_folder", "evaluate": "dronegates_jax.evaluation",
    # needs the gymnax extra; loads (and imports gymnax) only when asked for
    "make_gymnax": "dronegates_jax.gymnax_env",
}
_SUBMODULES = ("imm", "env", "gates", "geometry", "params", "trajectory", "evaluation", "training", "ppo_loop",
               "networks", "run_folder", "brax_env", "gym_env", "gymnax_env",
               "plots", "figures", "scripted", "io", "cli", "scenarios", "presets", "train_config", "compilation",
               "evaluator", "resume", "run_plan", "checkpoints", "epochs", "program_cache", "course", "overrides",
               "distributed")

__all__ = sorted(_ATTRS) + ["ACTION_SIZE", "imm"]


def __getattr__(name):
    if name in _ATTRS:
        value = getattr(importlib.import_module(_ATTRS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        module = importlib.import_module(f"dronegates_jax.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module 'dronegates_jax' has no attribute {name!r}")


def __dir__():
    return __all__
