"""The gymnax path (the gymnax extra): a real ``gymnax`` Environment, stepped
against ``dg.step`` until the first episode end and then onto a fresh course,
the episode ends as gymnax reports them (five values in gymnax 0.0.x, six in
1.x), gymnax's own wrappers and space checks, params vmapped without
retracing, and (``-m slow``) rejax's PPO training it. Skipped when gymnax is
not installed."""

import subprocess
import sys

import numpy as np
import pytest

gymnax = pytest.importorskip("gymnax")

import chex  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from gymnax.environments import environment, spaces  # noqa: E402

import dronegates_jax as dg  # noqa: E402
from dronegates_jax.wrappers import gymnax_env  # noqa: E402
from dronegates_jax.env.core import BOUNDARY, SUCCESS, TIMEOUT  # noqa: E402

SIX = gymnax_env.STEP_RETURNS == 6
_core_reset = jax.jit(dg.reset)
_core_step = jax.jit(dg.step)
UP = jnp.array([0.0, 0.0, 1.0])  # straight up: out of the 3 m box in at most 30 steps
HOVER = jnp.zeros(3)


@pytest.fixture(scope="module")
def made():
    return dg.make_gymnax("paper")


def _step(env, key, state, action, params):
    """gymnax's ``step`` in either interface -> (obs, state, reward, done, terminated, truncated, info)."""
    out = env.step(key, state, action, params)
    if SIX:
        obs, state, reward, terminated, truncated, info = out
        return obs, state, reward, terminated | truncated, terminated, truncated, info
    obs, state, reward, done, info = out
    return obs, state, reward, done, info["terminated"], info["truncated"], info


def _same(a, b) -> None:
    """Equal pytrees: integers and flags exactly, floats to float32 round-off.
    gymnax's ``step`` is one program (step, reset and the select) and
    ``dg.step`` another; XLA fuses them differently, which moves the filter's
    covariances (~1e-4 m^2) in their last bits (1e-20 .. 1e-16 seen)."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
        else:
            np.testing.assert_array_equal(x, y)


def test_is_a_gymnax_environment_with_gymnax_spaces(made):
    env, params = made
    assert isinstance(env, environment.Environment) and isinstance(params, environment.EnvParams)
    assert env.name == "DroneGates-v0" and env.num_actions == 3
    obs_space, act_space = env.observation_space(params), env.action_space(params)
    assert isinstance(obs_space, spaces.Box) and isinstance(act_space, spaces.Box)
    assert obs_space.shape == (dg.OBS_SIZE,) and act_space.shape == (3,)
    assert act_space.low == -1.0 and act_space.high == 1.0
    # gymnax's own space checks, on what the env returns and on its samples
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key, params)
    assert obs.shape == obs_space.shape and obs.dtype == obs_space.dtype and bool(obs_space.contains(obs))
    action = act_space.sample(key)
    assert bool(act_space.contains(action)) and not bool(act_space.contains(action + 2.5))
    obs, *_ = _step(env, key, state, action, params)
    assert bool(obs_space.contains(obs))
    # the limit where gymnax keeps it, equal to the course's, and the gymnax state's time
    assert int(params.max_steps_in_episode) == 200 and float(params.course.max_steps) == 200.0
    assert int(state.time) == 0


def test_make_gymnax_and_replace_route_course_fields():
    env, params = dg.make_gymnax("intercept", meas_dropout=0.5, max_steps_in_episode=30)
    assert float(params.course.gate_speed) == pytest.approx(0.18)  # the scenario's, kept
    assert float(params.course.meas_dropout) == 0.5 and int(params.max_steps_in_episode) == 30
    assert float(params.course.max_steps) == 30.0
    p2 = params.replace(gate_speed_mult=2.0, max_steps=50)
    assert float(p2.course.gate_speed_mult) == 2.0 and int(p2.max_steps_in_episode) == 50
    assert float(p2.course.max_steps) == 50.0 and float(params.course.gate_speed_mult) == 1.0
    with pytest.raises(ValueError, match="unknown scenario"):
        dg.make_gymnax("nope")
    with pytest.raises(ValueError, match="same limit"):
        params.replace(max_steps=10, max_steps_in_episode=20)
    with pytest.raises(ValueError, match="whole number"):
        params.replace(max_steps_in_episode=10.5)
    with pytest.raises(ValueError):
        dg.make_gymnax("paper", gate_radius=-1.0)  # EnvParams.validate()


def test_steps_like_dg_step_until_the_episode_ends_then_a_fresh_course(made):
    env, params = made
    params = params.replace(max_steps_in_episode=15)
    key = jax.random.PRNGKey(3)
    obs, state = env.reset(key, params)
    obs_c, state_c = _core_reset(key, params.course)
    _same((obs, state.core), (obs_c, state_c))
    actions = jax.random.uniform(jax.random.PRNGKey(4), (15, 3), minval=-0.3, maxval=1.0)
    for t in range(15):
        k = jax.random.fold_in(key, t)
        k_step, k_reset = jax.random.split(k)  # how gymnax's step splits its key
        obs, state, reward, done, terminated, truncated, info = _step(env, k, state, actions[t], params)
        obs_c, state_c, reward_c, done_c, info_c = _core_step(k_step, state_c, actions[t], params.course)
        np.testing.assert_allclose(reward, reward_c, rtol=1e-6, err_msg=f"step {t}")
        assert bool(done) == bool(done_c), t
        if not bool(done_c):
            _same((obs, state.core), (obs_c, state_c))
            assert int(state.time) == t + 1
            continue
        # the limit, with the paper's penalty_timeout = 0: a truncation
        assert t == 14 and int(info["outcome"]) == TIMEOUT
        assert bool(truncated) and not bool(terminated)
        # gymnax's auto-reset: a new episode from the reset half of the key, a fresh course
        obs_r, state_r = _core_reset(k_reset, params.course)
        _same((obs, state.core), (obs_r, state_r))
        assert int(state.time) == 0
        assert not np.allclose(state.core.gates.pos, state_c.gates.pos)
        break
    else:
        pytest.fail("no episode end at max_steps_in_episode")


def test_episode_ends_terminated_or_truncated_as_gymnax_reports_them(made):
    env, params = made
    key = jax.random.PRNGKey(1)

    def run(p, action, limit):
        _, state = env.reset(key, p)
        for t in range(limit):
            _, state, reward, done, terminated, truncated, info = _step(env, jax.random.fold_in(key, t), state,
                                                                        action, p)
            if bool(done):
                return t + 1, bool(terminated), bool(truncated), info
        pytest.fail("the episode did not end")

    # a crash: terminated, whatever the timeout rule
    steps, terminated, truncated, info = run(params, UP, 40)
    assert steps <= 30 and terminated and not truncated
    assert int(info["outcome"]) == BOUNDARY and bool(info["crashed"]) and not bool(info["success"])
    assert int(info["gates_passed"]) == 0
    # the time limit: truncated with the paper's rule, terminated under a timeout penalty
    steps, terminated, truncated, info = run(params.replace(max_steps_in_episode=6), HOVER, 10)
    assert (steps, terminated, truncated) == (6, False, True) and int(info["outcome"]) == TIMEOUT
    steps, terminated, truncated, info = run(params.replace(max_steps_in_episode=6, penalty_timeout=-100.0), HOVER, 10)
    assert (steps, terminated, truncated) == (6, True, False) and int(info["outcome"]) == TIMEOUT
    if SIX:
        assert "final_observation" in info  # gymnax 1.x's own addition


def test_a_success_is_terminated_and_reported():
    # a course the scripted flyer of benchmarks (fly at the gates' centres) cannot miss:
    # static gates at the box's centre line, the drone spawned on it
    env, params = dg.make_gymnax("paper", pattern_probs=(1.0, 0, 0, 0, 0), spawn_low=(0.0, 2.5, 1.5),
                                 spawn_high=(0.1, 2.5, 1.5), meas_noise_std=0.0, max_steps_in_episode=200)
    key = jax.random.PRNGKey(5)
    _, state = env.reset(key, params)
    for t in range(200):
        gate_y, gate_z = state.core.gates.pos[jnp.minimum(state.core.gates_passed, 2)]
        gap = jnp.array([gate_y - state.core.pos[1], gate_z - state.core.pos[2]])
        # full x speed once lined up, a crawl while the lateral gap is over 5 cm
        steer = jnp.array([jnp.where(jnp.abs(gap).max() < 0.05, 1.0, 0.1), *(gap / 0.1)])
        _, state, reward, done, terminated, truncated, info = _step(env, jax.random.fold_in(key, t), state,
                                                                    jnp.clip(steer, -1, 1), params)
        if bool(done):
            break
    assert bool(terminated) and not bool(truncated)
    assert int(info["outcome"]) == SUCCESS and bool(info["success"]) and int(info["gates_passed"]) == 3
    assert float(info["r_complete"]) == 100.0


def test_gymnax_log_wrapper_counts_episodes_as_eq6_does(made):
    # PureJaxRL's LogWrapper over a batch: hovering earns exactly the time
    # penalty, -0.65 a step (no move, no forward reward; eq. 6), for 8 steps.
    from gymnax.wrappers.purerl import LogWrapper

    env, params = made
    params = params.replace(max_steps_in_episode=8)
    log = LogWrapper(env)
    n = 4
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    _, state = jax.vmap(log.reset, in_axes=(0, None))(keys, params)
    step = jax.jit(jax.vmap(log.step, in_axes=(0, 0, 0, None)))
    ended = []
    for t in range(17):
        out = step(jax.random.split(jax.random.PRNGKey(t), n), state, jnp.zeros((n, 3)), params)
        state, info = out[1], out[-1]
        if bool(info["returned_episode"].all()):
            ended.append(t + 1)
            np.testing.assert_allclose(info["returned_episode_returns"], -0.65 * 8, rtol=1e-5)
            np.testing.assert_array_equal(info["returned_episode_lengths"], 8)
    assert ended == [8, 16]


def test_gymnax_gym_wrapper_runs_it():
    # gymnax's own Gymnasium adapter: reset, steps until an auto-reset, spaces converted
    from gymnax.wrappers.gym import GymnaxToGymWrapper

    env, params = dg.make_gymnax("paper", max_steps_in_episode=5)
    g = GymnaxToGymWrapper(env, params, seed=0)
    assert g.observation_space.shape == (dg.OBS_SIZE,) and g.action_space.shape == (3,)
    obs, _ = g.reset(seed=1)
    assert g.observation_space.contains(np.asarray(obs))
    ends = 0
    for _ in range(10):
        obs, reward, terminated, truncated, info = g.step(np.zeros(3, np.float32))
        ends += bool(truncated)
        assert g.observation_space.contains(np.asarray(obs))
    assert ends == 2


def test_params_vmap_without_retracing(made):
    env, params = made

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(keys, states, actions, p):
        return jax.vmap(env.step)(keys, states, actions, p)

    chex.clear_trace_counter()
    limits, mults = (3, 5, 7, 9), (0.5, 1.0, 2.0, 4.0)
    p = jax.tree.map(lambda *xs: jnp.stack(xs), *[params.replace(max_steps_in_episode=m, gate_speed_mult=g)
                                                    for m, g in zip(limits, mults)])
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    _, states = jax.vmap(env.reset)(keys, p)
    done_at = [None] * 4
    for t in range(9):
        out = batched(jax.random.split(jax.random.PRNGKey(t), 4), states, jnp.zeros((4, 3)), p)
        states = out[1]
        done = np.asarray(out[3] | out[4]) if SIX else np.asarray(out[3])
        for i in np.flatnonzero(done):
            done_at[i] = done_at[i] or t + 1
    assert done_at == list(limits)  # each env ended at its own limit
    # other values, same shapes: the same program
    p2 = p.replace(max_steps_in_episode=jnp.full(4, 11, jnp.int32), gate_speed_mult=jnp.full(4, 3.0, jnp.float32))
    batched(jax.random.split(jax.random.PRNGKey(99), 4), states, jnp.zeros((4, 3)), p2)


def test_importing_the_package_does_not_import_gymnax():
    # gymnax is an optional extra: the package must import without it
    code = "import sys, dronegates_jax as dg; assert 'gymnax' not in sys.modules; assert 'make_gymnax' in dir(dg)"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.slow
def test_rejax_ppo_return_rises():
    # rejax's PPO at its defaults (64 envs, 64 steps, 16 minibatches, 8 epochs,
    # its 128-episode evaluation) on the paper's course, for 16k steps: enough
    # to lift the return above the untrained policy's (crashes ~68 steps in).
    rejax = pytest.importorskip("rejax")
    if SIX:
        pytest.skip("rejax 0.1.3 unpacks gymnax 0.0.9's five-value step; this gymnax returns six")
    env, params = dg.make_gymnax("paper")
    algo = rejax.PPO.create(env=env, env_params=params, total_timesteps=16_384, eval_freq=16_384)
    _, (lengths, returns) = jax.jit(algo.train)(jax.random.PRNGKey(0))
    first, last = float(returns[0].mean()), float(returns[-1].mean())
    assert returns.shape == (2, 128)
    assert last > first + 10.0, (first, last)
