"""Brax PPO on the course: settings and loop, the run (``run.train``), its plan, epochs,
checkpoints, resume and the optional curriculum."""
