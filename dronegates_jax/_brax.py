"""Brax, imported once: the pieces this package uses, with Brax's import-time
print kept off stdout.

Brax (through mujoco) prints "Failed to import warp" on stdout the first time
it is imported in a process; a command line's output should not start with it.
Modules of this package take their Brax names from here
(``from dronegates_jax._brax import running_statistics``), never from Brax.
"""

from __future__ import annotations

import contextlib
import io


@contextlib.contextmanager
def quiet_stdout():
    """Sends stdout to nowhere while the block runs (the first Brax import prints there)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


with quiet_stdout():
    from brax import envs
    from brax.envs.base import Env, State, Wrapper
    from brax.envs.wrappers.training import VmapWrapper
    from brax.training import acting, gradients, types
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import losses as ppo_losses
    from brax.training.agents.ppo import networks as ppo_networks

__all__ = ["Env", "State", "VmapWrapper", "Wrapper", "acting", "envs", "gradients", "ppo_losses", "ppo_networks",
           "quiet_stdout", "running_statistics", "specs", "types"]
