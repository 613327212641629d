"""Machinery around JAX, below everything that models the course: atomic files, compile options, the
compiled-program cache and its keys, and several processes (launch, output relay, collectives, exit handling)."""
