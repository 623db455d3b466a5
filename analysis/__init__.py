"""Research probes: what a checkpoint or a dataset shows, not how fast the code runs (that is benchmarks/).

Run from the repository root as modules, e.g. `python -m analysis.answer_kinds workdirs/r0_a`; each
module's docstring holds its command. docs/EXPERIMENTS.md cites their tables.
"""
