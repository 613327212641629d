"""Run folders on disk: what train.py writes and ``load_run`` reads."""
