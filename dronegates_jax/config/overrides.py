"""``--set KEY=VALUE``: settings given on a command line, parsed and typed.

KEY is an EnvParams field (the course, see course.py) or, on train.py, a
setting of the chosen preset (its keys in ``PRESETS[preset]``: learning_rate,
num_updates_per_batch, hidden, aim_gain, ...). A key both claim is written
``env.KEY`` or ``preset.KEY``. Values are typed by the field's default:

- EnvParams leaves (float32): one number for a scalar; ``a,b,c`` for a vector
  (the length EnvParams.validate accepts: gate_x may have any); a matrix's
  numbers row by row (imm_transition, (M, M) for M filter models: ``a,b,c,d`` is [[a, b], [c, d]]);
- static fields and preset settings by their default's type: a str as it is,
  a bool as true/false (1/0, yes/no, on/off), an int a whole number, a float a
  finite number, a tuple ``a,b`` of its elements' type (hidden=64,64).

Errors are ``SettingError``s, one line saying what to write instead. The
result is JSON values (config.json keeps them as they are).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import textwrap
from typing import Any, Sequence

import numpy as np

from dronegates_jax.config.course import differences, field_defaults
from dronegates_jax.config.presets import PRESETS
from dronegates_jax.env.scenarios import SCENARIOS

ENV, PRESET = "env", "preset"
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


class SettingError(ValueError):
    """A ``--set`` that cannot be used, with a one-line message."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """What ``--set`` gave: EnvParams fields (``env``) and preset settings
    (``preset``), name -> JSON value, in the order given."""

    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    preset: dict[str, Any] = dataclasses.field(default_factory=dict)


def preset_settings(preset: str) -> dict[str, Any]:
    """The keys ``--set`` may give for ``preset`` (its settings but ``env``) with their defaults."""
    return {k: v for k, v in PRESETS[preset].items() if k != "env"}


def parse_sets(items: Sequence[str], preset: str | None = None) -> Settings:
    """Parses ``--set`` items (``KEY=VALUE`` strings) against EnvParams' fields
    and, where ``preset`` is given (train.py), that preset's settings."""
    fields = field_defaults()
    settings = preset_settings(preset) if preset is not None else {}
    out = Settings()
    for item in items:
        key, eq, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key:
            raise SettingError(f"--set {item!r}: write KEY=VALUE, e.g. --set meas_dropout=0.5")
        side, name = _claim(key, fields, settings, preset)
        target = out.env if side == ENV else out.preset
        if name in target:
            raise SettingError(f"--set {name} is given twice; give it once")
        if not text:
            raise SettingError(f"--set {key}= has no value; write {key}=VALUE")
        if side == ENV:
            default, leaf = fields[name]
            target[name] = _leaf(name, text, default) if leaf else _typed(name, text, default)
        else:
            target[name] = _typed(name, text, settings[name])
    return out


def _claim(key: str, fields: dict, settings: dict, preset: str | None) -> tuple[str, str]:
    """(ENV or PRESET, the bare name) for ``key``, or a SettingError."""
    side, dot, rest = key.partition(".")
    if dot and side in (ENV, PRESET):
        known = fields if side == ENV else settings
        if rest not in known:
            raise _unknown(key, rest, known, "an EnvParams field" if side == ENV else
                           f"a setting of the {preset} preset")
        return side, rest
    in_env, in_preset = key in fields, key in settings
    if in_env and in_preset:
        raise SettingError(f"--set {key}: both an EnvParams field and a setting of the {preset} preset; "
                           f"write env.{key}=VALUE or preset.{key}=VALUE")
    if in_env or in_preset:
        return (ENV if in_env else PRESET), key
    others = [name for name, p in PRESETS.items() if name != preset and key in p]
    if others:
        where = (f"a setting of the {' and '.join(others)} preset{'s' * (len(others) > 1)}, not of {preset}" if preset else
                 "a training setting (train.py --set); eval.py's --set takes EnvParams fields")
        raise SettingError(f"--set {key}: {where}")
    raise _unknown(key, key, {**fields, **settings}, "an EnvParams field" + (
        f" or a setting of the {preset} preset" if preset else ""))


def _unknown(given: str, name: str, known: dict, what: str) -> SettingError:
    near = difflib.get_close_matches(name, list(known), n=3)
    hint = f"did you mean {' or '.join(near)}?" if near else f"the keys: {', '.join(known)}"
    return SettingError(f"--set {given}: not {what}; {hint}")


def _leaf(name: str, text: str, default: Any) -> Any:
    """A float32 leaf: a float, a list, or a list of rows for the default's shape."""
    numbers = [_number(name, part) for part in text.split(",")]
    shape = np.shape(default) if default is not None else (len(numbers),)
    if len(shape) == 0:
        if len(numbers) != 1:
            raise SettingError(f"--set {name} takes one number, got {len(numbers)} ({text})")
        return numbers[0]
    if len(shape) == 1:
        return numbers  # its length: EnvParams.validate says which lengths a field takes
    if len(shape) == 2 and shape[0] == shape[1]:  # imm_transition: (M, M) for however many models
        n = math.isqrt(len(numbers))
        if n * n != len(numbers):
            raise SettingError(f"--set {name} takes a square matrix row by row, M x M numbers for M filter "
                               f"models (e.g. {name}={','.join(f'{x:g}' for x in np.ravel(default))}), "
                               f"got {len(numbers)}")
        return np.reshape(numbers, (n, n)).tolist()
    size = math.prod(shape)
    if len(numbers) != size:
        raise SettingError(f"--set {name} takes {size} numbers, its {shape} matrix row by row "
                           f"(e.g. {name}={','.join(f'{x:g}' for x in np.ravel(default))}), got {len(numbers)}")
    return np.reshape(numbers, shape).tolist()


def _number(name: str, part: str) -> float:
    try:
        value = float(part)
    except ValueError:
        raise SettingError(f"--set {name}: {part.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise SettingError(f"--set {name}: {part.strip()!r} is not a finite number")
    return value


def _typed(name: str, text: str, default: Any) -> Any:
    """``text`` as a value of ``default``'s type (bool, int, float, str, or a tuple of them)."""
    if isinstance(default, bool):
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise SettingError(f"--set {name} takes true or false, got {text!r}")
    if isinstance(default, int):
        value = _number(name, text)
        if value != int(value):
            raise SettingError(f"--set {name} takes a whole number, got {text!r}")
        return int(value)
    if isinstance(default, float):
        return _number(name, text)
    if isinstance(default, str):
        return text
    if isinstance(default, (tuple, list)):
        element = default[0] if len(default) else ""
        return [_typed(name, part.strip(), element) for part in text.split(",")]
    raise SettingError(f"--set {name}: a {type(default).__name__} setting cannot be given on the command line")


def format_setting(value: Any) -> str:
    """A value as --set writes it: ``imm``, ``true``, ``0.001``, ``64,64``, a matrix row by row."""
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value)).lower()
    if isinstance(value, (tuple, list, np.ndarray)):
        return ",".join(format_setting(v) for v in np.ravel(np.asarray(value, dtype=object)))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return f"{float(value):g}"
    return str(value)


def help_text(trains: bool) -> str:
    """The scenarios (what each changes) and the --set keys with their defaults, for --help;
    the preset settings too where ``trains`` (train.py)."""
    def wrapped(items: dict[str, Any]) -> str:
        return textwrap.fill(", ".join(f"{k}={format_setting(v)}" for k, v in items.items()), width=100,
                             initial_indent="  ", subsequent_indent="  ")

    scenarios = [f"  {name}: " + (" ".join(f"{k}={format_setting(v)}" for k, v in differences(p).items())
                                  or "the defaults, EnvParams()") for name, p in SCENARIOS.items()]
    parts = ["scenarios (--scenario NAME):", *scenarios, "",
             "--set KEY=VALUE, EnvParams fields (with their defaults):",
             wrapped({k: d for k, (d, _) in field_defaults().items() if d is not None})]
    if trains:
        for name in PRESETS:
            env = PRESETS[name].get("env", {})
            parts += ["", f"--set KEY=VALUE, settings of the {name} preset (--preset {name}):",
                      wrapped(preset_settings(name)),
                      f"  and the env fields it sets: {wrapped(env).strip() if env else 'none'}"]
        parts += ["", textwrap.fill("the course is built in this order: the scenario, then the preset's env "
                                    "fields, then --set (and --drone-speed-mult, --gate-speed-mult), then "
                                    "--obs-mode", width=100)]
    return "\n".join(parts)
