"""The command lines (``train.py``, ``eval.py``): flags, one-line errors, progress.

Importing this package does not import JAX, so the commands can set XLA_FLAGS first."""
