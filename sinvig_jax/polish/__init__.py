"""LLM polishing of kept self-play dialogues (`python -m sinvig_jax.polish`): the paper's four steps
(`prompts`), parsing and the meaning filter (`dialogue`), and the batched chunk (`run`)."""

from sinvig_jax.polish.dialogue import Rejected, check_meaning, format_dialogue, parse_dialogue, polarity
from sinvig_jax.polish.run import Settings, polish_chunk

__all__ = ["Rejected", "Settings", "check_meaning", "format_dialogue", "parse_dialogue", "polarity", "polish_chunk"]
