"""The course a run trains on or is evaluated on (an EnvParams), built in one
order, each step on top of the one before:

1. a named scenario, ``dg.SCENARIOS[name]`` ("paper" = EnvParams(), the default);
2. the preset's env fields (the training recipe's choices around eq. 6: the
   fast preset's penalty_timeout and potential shaping; the paper preset adds none);
3. what was set (``--set KEY=VALUE``, ``TrainConfig.overrides["env"]``);
4. ``obs_mode`` (train.py's --obs-mode; eval.py keeps the run's own unless set).

Changes are JSON values, as config.json keeps them: a number for a scalar
field, a list for a vector, a list of rows for a matrix (imm_transition,
(M, M), row = from), and a static field's own value (obs_mode, a str; imm_models, a list).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from dronegates_jax.env.scenarios import SCENARIOS
from dronegates_jax.params import EnvParams


def field_defaults() -> dict[str, tuple[Any, bool]]:
    """EnvParams field name -> (its default, whether it is a pytree leaf: a
    float32 scalar or array; otherwise a static field such as obs_mode)."""
    out = {}
    for f in dataclasses.fields(EnvParams):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        out[f.name] = (default, f.metadata.get("pytree_node", True))
    return out


def scenario(name: str) -> EnvParams:
    """``SCENARIOS[name]``; ValueError listing the scenarios when there is none of that name."""
    if name not in SCENARIOS:
        raise ValueError(f"--scenario {name!r} is unknown; use one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def with_changes(params: EnvParams, changes: Mapping[str, Any]) -> EnvParams:
    """``params`` with ``changes`` (field -> JSON value) applied; leaves become
    float32 arrays (so an (M, M) list of rows is a matrix). ValueError naming
    any key that is not an EnvParams field. Not validated."""
    fields = field_defaults()
    unknown = sorted(set(changes) - set(fields))
    if unknown:
        raise ValueError(f"{', '.join(unknown)}: not EnvParams fields")
    return params.replace(**{k: np.asarray(v, np.float32) if fields[k][1] else v for k, v in changes.items()})


def build_course(name: str, *changes: Mapping[str, Any], obs_mode: str | None = None) -> EnvParams:
    """Scenario ``name``, then each mapping of ``changes`` in order, then
    ``obs_mode`` (None: the scenario's), validated (ValueError, one line)."""
    params = scenario(name)
    for change in changes:
        params = with_changes(params, change)
    if obs_mode is not None:
        params = params.replace(obs_mode=obs_mode)
    return params.validate()


def differences(params: EnvParams, base: EnvParams | None = None) -> dict[str, Any]:
    """The fields of ``params`` (name -> its value) that differ from ``base`` (default EnvParams())."""
    base = EnvParams() if base is None else base
    out = {}
    for f in dataclasses.fields(EnvParams):
        a, b = getattr(params, f.name), getattr(base, f.name)
        same = a == b if isinstance(a, str) or isinstance(b, str) else (
            np.shape(a) == np.shape(b) and np.array_equal(np.asarray(a), np.asarray(b)))
        if not same:
            out[f.name] = a
    return out
