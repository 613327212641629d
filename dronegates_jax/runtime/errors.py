"""The one-line error every command line and process ends with on bad input."""

from __future__ import annotations

import sys


def fail(message: str, code: int = 2):
    """Prints ``error: message`` (one line) to stderr and exits with ``code``."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(code)
