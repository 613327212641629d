"""Machinery around JAX, below everything that models the course: atomic files, compile options,
the compiled-program cache, and the collectives of several processes."""
