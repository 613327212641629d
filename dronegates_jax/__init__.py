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

from dronegates_jax.constants import ACTION_SIZE, OBS_SIZE, OUTCOMES  # JAX-free

_ATTRS = {
    "EnvParams": "dronegates_jax.params", "OBS_MODES": "dronegates_jax.params", "PATTERNS": "dronegates_jax.params",
    "EnvState": "dronegates_jax.env.core", "reset": "dronegates_jax.env.core", "step": "dronegates_jax.env.core",
    "PAPER_FILTER": "dronegates_jax.env.scenarios",
    "SCENARIOS": "dronegates_jax.env.scenarios",
    "load_run": "dronegates_jax.storage.run_folder", "evaluate": "dronegates_jax.evaluation.rollout",
    # needs the gymnax extra; loads (and imports gymnax) only when asked for
    "make_gymnax": "dronegates_jax.wrappers.gymnax_env",
}
# The subpackages, bottom layer first (pyproject.toml's import-linter contract
# holds the order), and the modules users reach as ``dg.<name>`` or
# ``from dronegates_jax import <name>`` (``imm``, ``scripted``, ...).
_SUBMODULES = {name: f"dronegates_jax.{name}" for name in (
    "constants", "params", "runtime", "viz", "filters", "env", "wrappers", "policy", "storage", "evaluation",
    "config", "training", "cli")}
_SUBMODULES.update({
    "imm": "dronegates_jax.filters.imm", "gates": "dronegates_jax.env.gates",
    "geometry": "dronegates_jax.env.geometry", "trajectory": "dronegates_jax.env.trajectory",
    "scenarios": "dronegates_jax.env.scenarios", "brax_env": "dronegates_jax.wrappers.brax_env",
    "gym_env": "dronegates_jax.wrappers.gym_env", "gymnax_env": "dronegates_jax.wrappers.gymnax_env",
    "networks": "dronegates_jax.policy.networks", "scripted": "dronegates_jax.evaluation.scripted",
    "figures": "dronegates_jax.evaluation.figures", "plots": "dronegates_jax.viz.plots",
    "run_folder": "dronegates_jax.storage.run_folder", "presets": "dronegates_jax.config.presets",
    "course": "dronegates_jax.config.course", "overrides": "dronegates_jax.config.overrides",
})

__all__ = sorted(_ATTRS) + ["ACTION_SIZE", "OBS_SIZE", "OUTCOMES", "imm"]


def __getattr__(name):
    if name in _ATTRS:
        value = getattr(importlib.import_module(_ATTRS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        module = importlib.import_module(_SUBMODULES[name])
        globals()[name] = module
        return module
    raise AttributeError(f"module 'dronegates_jax' has no attribute {name!r}")


def __dir__():
    return __all__
