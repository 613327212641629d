"""dronegates_jax: a pure-JAX drone course of moving gates, an IMM gate
predictor, and a Brax PPO trainer (Marino & Guglieri, Aerospace 2024).

    import jax, dronegates_jax as dg
    params = dg.EnvParams()
    obs, state = dg.reset(jax.random.PRNGKey(0), params)
    obs, state, reward, done, info = dg.step(key, state, action, params)
"""

from dronegates_jax import imm
from dronegates_jax.env import OBS_SIZE, OUTCOMES, EnvState, reset, step
from dronegates_jax.params import OBS_MODES, PATTERNS, EnvParams

ACTION_SIZE = 3

__all__ = ["EnvParams", "EnvState", "reset", "step", "imm", "OBS_MODES", "OBS_SIZE", "OUTCOMES",
           "PATTERNS", "ACTION_SIZE", "load_run", "evaluate"]


def __getattr__(name):
    # Training and evaluation pull in Brax; import them only when asked for.
    if name == "load_run":
        from dronegates_jax.training import load_run
        return load_run
    if name == "evaluate":
        from dronegates_jax.evaluation import evaluate
        return evaluate
    raise AttributeError(f"module 'dronegates_jax' has no attribute {name!r}")
