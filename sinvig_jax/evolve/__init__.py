"""Self-evolution (`python -m sinvig_jax.evolve`): R0, then rounds of self-play -> polish -> mix -> train
-> evaluate (`loop`), and the per-round report (`report`)."""

from sinvig_jax.evolve.loop import EvolveError, evolve

__all__ = ["EvolveError", "evolve"]
