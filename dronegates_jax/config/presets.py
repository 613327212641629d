"""The training presets: PPO settings, network and the env fields each adds
to the course (``env``), by name; ``TrainConfig.resolved`` (train_config.py)
turns one into the settings a run uses.

Plain data (no imports), so a command line can list them before JAX loads.
Units: the learning rate per gradient step, ``hidden`` as layer widths,
``rollout_transitions`` / ``minibatch_transitions`` in env transitions,
``forward_bias`` and ``aim_gain`` in pre-squash action units (networks.py).
"""

# Table 2 (Stable-Baselines3's PPO defaults) mapped onto Brax. SB3 collects
# n_steps = 2048 transitions per update from its one env and cuts them into
# minibatches of 64: here num_envs * unroll_length = 2048 (unroll 2 at 1024
# envs; 1 beyond 2048 envs) and each minibatch is 64 transitions. SB3's
# MlpPolicy: separate 64x64 tanh networks, orthogonal init (sqrt 2 hidden, 0.01
# policy head), an unsquashed Gaussian with state-independent log std (init
# std 1) whose samples are clipped to the action box, no observation
# normalisation. The environment is the paper's as written: eq. 6 only, the
# time limit a truncation.
PAPER = dict(
    learning_rate=3e-4, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=0.0,
    normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5, num_updates_per_batch=10,
    rollout_transitions=2048, minibatch_transitions=64, reward_scaling=1.0, normalize_observations=False,
    learning_rate_schedule="constant",
    hidden=(64, 64), activation="tanh", distribution="normal", init="sb3", forward_bias=0.0, aim_gain=0.0,
    curriculum_field="none", curriculum_start=0.0, curriculum_fraction=0.0,
    env={},
)
# The default: the policy is the network alone (no steering prior, no forward
# bias: ``aim_gain = forward_bias = 0``), trained with the settings that
# reached the highest success on this machine within the time of one Brax
# point-mass run (benchmarks/bench_train.py). Beyond the paper: a timeout is a
# failure (-100, terminal; the elapsed-time fraction is in the observation),
# potential-based lateral shaping (c = 2 per m, its gamma the discount's, so
# it leaves the optimal policy as it was), Brax's running observation
# normalisation, 8 minibatches of num_envs/8 envs x 10 steps, 5 passes, a
# discount of 0.995 (an episode is ~65 steps: the gates' reward and the
# failure penalties reach its first steps), 32x32 tanh networks (as good as
# 64x64 here at a third of the update's cost), the learning rate falling
# linearly from 2e-3 to 0 over the run, and a curriculum over the course:
# the rings' radius widened to 0.8 m at the start and narrowed linearly to
# the course's own over the first 30 % of the steps (curriculum.py; the
# evaluation is always on the course itself), and an entropy bonus of 0.01
# (without it some seeds settle on backing out of the start wall to wait for
# a gate far to the side). See docs/training.md.
FAST = dict(
    learning_rate=2e-3, discounting=0.995, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=1e-2,
    normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5, num_updates_per_batch=5,
    unroll_length=10, num_minibatches=8, reward_scaling=1.0, normalize_observations=True,
    learning_rate_schedule="linear",
    hidden=(32, 32), activation="tanh", distribution="tanh_normal", init="lecun", forward_bias=0.0, aim_gain=0.0,
    curriculum_field="gate_radius", curriculum_start=0.8, curriculum_fraction=0.3,
    env=dict(penalty_timeout=-100.0, shaping_lateral=2.0, shaping_gamma=0.995),
)
# Opt-in: a residual policy around hand-written steering, named as such. The
# network's output is added to steering at the predicted crossing point in
# space (lateral pre-squash means = 20 x the crossing offset) and in time (the
# x mean starts at the observation's pace) (aim_gain, networks.py); otherwise
# the settings that reached the highest success in 300k steps with that prior.
RESIDUAL = dict(
    FAST, learning_rate=1e-3, discounting=0.99, hidden=(64, 64), aim_gain=20.0, unroll_length=5, entropy_cost=0.0,
    curriculum_field="none", curriculum_start=0.0, curriculum_fraction=0.0,
    env=dict(FAST["env"], shaping_gamma=0.99),
)
PRESETS = {"paper": PAPER, "fast": FAST, "residual": RESIDUAL}
DEFAULT_TIMESTEPS = 800_000
"""A run's env steps unless it asks for others (train.py --timesteps) or its
scenario has its own (SCENARIO_TIMESTEPS): the default preset's budget, which
fits the time goal of benchmarks/bench_train.py."""
SCENARIO_TIMESTEPS = {"intercept": 3_000_000}
"""Default budgets of the scenarios that need more than DEFAULT_TIMESTEPS: on
``intercept`` the gates outrun the drone's lateral reach and the network alone
is still learning to meet them at 800k steps (docs/training.md)."""


def default_timesteps(scenario: str) -> int:
    """A run's env steps on ``scenario`` when it does not ask for a number."""
    return SCENARIO_TIMESTEPS.get(scenario, DEFAULT_TIMESTEPS)
