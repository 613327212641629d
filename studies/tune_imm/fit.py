"""The fit of studies/tune_imm: a filter's noises, rates and transition
matrix by gradient descent (optax Adam on log-parameters and transition-matrix
logits), minimising its crossing error on the windows relative to another
predictor's, with the optional terms of ``FitTerms``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

import dronegates_jax as dg
from dronegates_jax.env.core import filter_config
from studies.tune_imm.windows import window_errors


@dataclasses.dataclass(frozen=True)
class FitTerms:
    """The terms of the loss beside the mean error ratio: ``hinge`` x the mean
    excess of a cell's ratio over its target (``targets[pattern]``, else 1),
    and ``separation`` x the shortfall of the CA mode's mean probability on the
    manoeuvre pattern above the bounce pattern's from ``sep_target``."""
    hinge: float = 0.0
    targets: dict = dataclasses.field(default_factory=dict)
    separation: float = 0.0
    sep_target: float = 0.0


def to_theta(params: dg.EnvParams, mode: str) -> dict:
    if mode == "cv":
        return {"log_q": jnp.log(jnp.reshape(params.cv_q, (1,)))}
    T = jnp.asarray(params.imm_transition)
    rates = jnp.asarray(params.imm_rates)
    return {"log_q": jnp.log(jnp.asarray(params.imm_q)), "logits": jnp.log(T),
            "log_rates": jnp.log(jnp.where(rates > 0, rates, 1.0))}


def from_theta(params: dg.EnvParams, mode: str, theta: dict) -> dg.EnvParams:
    if mode == "cv":
        return params.replace(cv_q=jnp.exp(theta["log_q"][0]))
    rated = jnp.asarray([m != "cv" for m in params.imm_models])
    return params.replace(imm_q=jnp.exp(theta["log_q"]), imm_transition=jax.nn.softmax(theta["logits"], axis=1),
                          imm_rates=jnp.where(rated, jnp.exp(theta["log_rates"]), 0.0))


def _loss(params: dg.EnvParams, mode: str, data, baseline, terms: FitTerms):
    """The fit's loss of theta (``fit``'s docstring)."""
    ca = params.imm_models.index("ca") if "ca" in params.imm_models else None
    man, bounce = dg.PATTERNS.index("manoeuvre"), dg.PATTERNS.index("bounce")

    def loss(theta):
        p0 = from_theta(params, mode, theta).replace(obs_mode=mode)
        total, ca_prob = 0.0, {}
        for ((g, pat), d), b in zip(data, baseline):
            p = p0.replace(gate_speed_mult=g)
            err, probs = window_errors(filter_config(p), p, *d)
            ratio = jnp.mean(err) / b
            target = terms.targets.get(dg.PATTERNS[pat], 1.0)
            total = total + (ratio + terms.hinge * jax.nn.relu(ratio - target)) / len(data)
            if mode == "imm" and ca is not None and terms.separation > 0:
                ca_prob[(g, pat)] = jnp.mean(probs[:, ca])
        for g in sorted({g for (g, _) in ca_prob if (g, man) in ca_prob and (g, bounce) in ca_prob}):
            total = total + terms.separation * jax.nn.relu(terms.sep_target - ca_prob[(g, man)] + ca_prob[(g, bounce)])
        return total

    return loss


def fit(params: dg.EnvParams, mode: str, data, baseline, steps: int, lr: float,
        terms: FitTerms = FitTerms()) -> tuple[dg.EnvParams, list]:
    """Fits ``mode``'s filter: minimises the mean over cells (gate speed x
    pattern) of its error relative to ``baseline`` (that cell's error of
    another predictor), plus ``terms.hinge`` x the mean excess of that ratio
    over its target (``terms.targets[pattern]``, else 1: a cell where the fit
    would miss it costs more), plus ``terms.separation`` x the shortfall of the
    CA mode's mean probability on the manoeuvre pattern above the bounce
    pattern's from ``terms.sep_target``, at each gate speed (the IMM's modes
    must tell the two apart). Returns the fitted params and the loss at every step."""
    theta = to_theta(params, mode)
    loss = _loss(params, mode, data, baseline, terms)
    opt = optax.adam(optax.exponential_decay(lr, steps, 0.1))  # lr -> lr / 10 over the fit
    opt_state = opt.init(theta)

    @jax.jit
    def update(theta, opt_state):
        value, grad = jax.value_and_grad(loss)(theta)
        upd, opt_state = opt.update(grad, opt_state)
        return optax.apply_updates(theta, upd), opt_state, value

    history = []
    for i in range(steps):
        theta, opt_state, value = update(theta, opt_state)
        history.append(float(value))
        if i % 25 == 0 or i == steps - 1:
            print(f"  {mode} step {i:4d} loss {float(value):.4f}", flush=True)
    return from_theta(params, mode, theta), history
