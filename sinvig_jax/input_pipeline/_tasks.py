"""The tasks and their sampling weights (`config.data.tasks`, `config.data.source_tasks`), and the
example shapes of a config."""

from __future__ import annotations

from typing import Any

from sinvig_jax.prompts import Task

TASKS: tuple[Task, ...] = tuple(Task)
TASK_IDS: dict[Task, int] = {t: i for i, t in enumerate(TASKS)}


def _shapes(config) -> tuple[int, int, int]:
    m = config.model
    return int(m.image_size), int(m.max_enc_text_len), int(m.max_dec_len)


def _source_tasks(config) -> dict[str, Any]:
    return dict(config.data.get("source_tasks", None) or {})


def task_weights(config, source: str | None = None) -> dict[Task, float]:
    """Enabled tasks with their weights (unknown names raise ValueError): `config.data.tasks`, or for
    a mixture `source` listed in `config.data.source_tasks` that source's own task weights (e.g. a
    referring-expression set used for grounding only)."""
    where, tasks = "config.data.tasks", config.data.tasks
    per_source = _source_tasks(config)
    if source is not None and source in per_source:
        where, tasks = f"config.data.source_tasks.{source}", per_source[source]
    out = {}
    for name, w in dict(tasks).items():
        try:
            task = Task(name)
        except ValueError:
            raise ValueError(f"{where}: unknown task {name!r}; expected one of "
                             f"{[t.value for t in Task]}") from None
        if float(w) < 0:
            raise ValueError(f"{where}.{name}: negative weight {w}")
        if float(w) > 0:
            out[task] = float(w)
    return out


def trained_tasks(config) -> list[Task]:
    """The tasks some mixture source trains (`task_weights` of config.data.tasks and of every
    config.data.source_tasks entry), in TASKS order."""
    trained = set(task_weights(config)).union(*(task_weights(config, s) for s in _source_tasks(config)))
    return [t for t in Task if t in trained]
