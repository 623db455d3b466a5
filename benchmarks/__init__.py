"""Benchmarks: how fast the code runs on this machine (train step, input pipeline, inference, ResNet,
beam cache, step profile, batch shapes). Research probes of checkpoints and data are in analysis/.

Run from the repository root as modules, e.g. `python -m benchmarks.bench_train --config
configs/tabletop_tiny.py`; each module's docstring holds its command. BENCHMARKS.md holds the figures.
"""
