"""The command lines (``train.py``, ``eval.py``): flags, one-line errors, progress.

Importing this package, ``cli.train`` or ``cli.eval`` does not import JAX, so the commands can set
XLA_FLAGS first; their work once JAX may load is in ``cli.train_steps`` and ``cli.eval_steps``."""
