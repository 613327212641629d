"""Brax PPO on the course: the PPO loop (ppo_loop) and its parts (ppo_settings,
ppo_state, ppo_rollout, ppo_loss, ppo_update), the run (``run.train``) with its config,
plan, epochs, checkpoints, resume and the optional curriculum."""
