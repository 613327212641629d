"""Figure 4's claim: after a gate change the filter needs about six
observations before its prediction of the gate centre at the crossing time is
within 5 % (relative error)."""

import jax
import numpy as np

import dronegates_jax as dg
from dronegates_jax.evaluation.scripted import steer_to_prediction

EPISODES, T = 256, 120


def prediction_errors(params):
    @jax.jit
    def run(key):
        def episode(k):
            k0, k1 = jax.random.split(k)
            obs, s = dg.reset(k0, params)

            def body(c, kk):
                obs, s = c
                obs, s2, r, d, info = dg.step(kk, s, steer_to_prediction(obs, params), params)
                return (obs, s2), (info["pred_error_rel"], info["gates_passed"], s.done, info["success"])

            return jax.lax.scan(body, (obs, s), jax.random.split(k1, T))[1]

        return jax.vmap(episode)(jax.random.split(key, EPISODES))

    rel, gp, was_done, success = (np.asarray(x) for x in run(jax.random.PRNGKey(0)))
    # Number of observations of the active gate so far (1 = the one at the gate change).
    count = np.ones_like(gp)
    for t in range(1, T):
        count[:, t] = np.where(gp[:, t] != gp[:, t - 1], 1, count[:, t - 1] + 1)
    count[:, 0] = 2  # step 0's observation is the second of gate 0 (reset saw the first)
    live = ~was_done & (gp < params.num_gates)
    return rel, count, live, success[:, -1]


def test_imm_error_at_crossing_time_below_5_percent_after_6_observations():
    rel, count, live, success = prediction_errors(dg.EnvParams())
    by_count = {n: float(np.median(rel[live & (count == n)])) for n in range(2, 13)}
    print("median relative error by observations since the gate change:",
          {n: round(v, 4) for n, v in by_count.items()})
    assert success.mean() > 0.9  # the controller flies the course, so every gate is tracked
    assert by_count[6] < 0.05
    # Right after a change the poorly initialised filter is clearly worse (the jump of Fig. 4).
    assert by_count[2] > 1.5 * by_count[6]
    # ...and it keeps improving as the drone closes in.
    assert by_count[12] < by_count[6]
