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
    env={},
)
# The default: what reached the highest success in 300k steps on this
# machine (benchmarks/bench_train.py). Beyond the paper: a timeout is a
# failure (-100, terminal, the elapsed-time fraction is in the observation),
# potential-based lateral shaping (c = 2 per m, policy-invariant), Brax's
# running observation normalisation, 8 minibatches of num_envs/8 envs x 5
# steps, 5 passes, the learning rate falling linearly from 1e-3 to 0 over the
# run, and a residual policy around steering at the predicted crossing point
# in space (proportional lateral steering) and in time (the x action starting
# at the observation's pace) (aim_gain, networks.py); the pace replaced the
# earlier forward bias of the x mean (0.55: 94.5 % against 97.7 % without it,
# seed 0). See README, "Making the course learnable".
FAST = dict(
    learning_rate=1e-3, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, entropy_cost=0.0,
    normalize_advantage=True, max_grad_norm=0.5, vf_loss_coefficient=0.5, num_updates_per_batch=5,
    unroll_length=5, num_minibatches=8, reward_scaling=1.0, normalize_observations=True,
    learning_rate_schedule="linear",
    hidden=(64, 64), activation="tanh", distribution="tanh_normal", init="lecun", forward_bias=0.0, aim_gain=20.0,
    env=dict(penalty_timeout=-100.0, shaping_lateral=2.0, shaping_gamma=0.99),
)
PRESETS = {"paper": PAPER, "fast": FAST}
