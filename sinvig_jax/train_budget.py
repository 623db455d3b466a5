"""The run's length under `train.time_budget_s`: how many steps fit in the budget, given the measured
pace of the steps and the costs of the evals and checkpoints still to come. Every process runs the same
steps (`process0_value`)."""

from __future__ import annotations

import jax
import numpy as np

# train.time_budget_s: the costs assumed for an eval and a checkpoint until the run has measured one
BUDGET_EVAL_GUESS_S = 30.0
BUDGET_CKPT_GUESS_S = 5.0


def process0_value(x: int) -> int:
    """`x` as process 0 has it, in every process (one collective; `x` itself in a single process)."""
    if jax.process_count() == 1:
        return int(x)
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int32(x)))


def _multiples(after: int, upto: int, every: int) -> int:
    """How many multiples of `every` lie in (after, upto]."""
    return upto // every - after // every if every > 0 else 0


def budget_total_steps(step: int, elapsed_s: float, budget_s: float, step_s: float, *, max_steps: int,
                       eval_every: int = 0, eval_s: float = 0.0, ckpt_every: int = 0, ckpt_s: float = 0.0) -> int:
    """The run's length under `train.time_budget_s`: the largest total in [step, max_steps] for which
    the steps left (at `step_s` each), the evals (every `eval_every` steps and at the end, `eval_s`
    each) and the checkpoints (every `ckpt_every` steps and at the end, `ckpt_s` each) end within
    `budget_s` of the run's start, `elapsed_s` of it being gone at `step`. `step` itself when nothing
    more fits (the run then ends there, with its final eval and checkpoint)."""
    if step_s <= 0:
        raise ValueError(f"step_s must be > 0, got {step_s}")

    def fits(total: int) -> bool:
        evals = (_multiples(step, total, eval_every) + (total % eval_every != 0)) if eval_every else 0
        ckpts = _multiples(step, total, ckpt_every) + (not ckpt_every or total % ckpt_every != 0)
        return elapsed_s + (total - step) * step_s + evals * eval_s + ckpts * ckpt_s <= budget_s

    lo, hi = step, max(step, max_steps)  # the cost only grows with the total: bisect for the last fit
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid - 1)
    return lo
