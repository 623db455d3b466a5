"""Worlds that bring evaluation parts of their own, reached by name, never imported by the core.

A generated world writes its name into every record (`meta["world"]`); a world registered here has a
module of evaluation parts (its scripted users, its metadata's breakdowns) that the generic evaluators
load by that name when the records carry it. So `sinvig_jax` does not import `data_pipelines.tabletop`:
the tabletop world's parts live in `data_pipelines/tabletop/evaluators.py`, next to the world.

A world's module provides (each optional to a caller that checks with `hasattr`):

* `scripted_users(records, styles, seed) -> list` (style-major; `SectionUnavailable` when the records
  cannot have one), `user_entry(user) -> dict` (what a game's log adds about its user), `STYLES`,
  `HELDOUT_STYLE`, `HRI_SUBSETS`: the games with a scripted user (`games.py`);
* `clue_breakdown(hit, on_object, records)`, `wrong_objects(objects, records)`: MT-VG split by the
  world's metadata (`grounding.py`); each returns None for records without it.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType
from typing import Any

WORLDS: dict[str, str] = {"tabletop": "data_pipelines.tabletop.evaluators"}  # name -> module
SCRIPTED_USER_WORLD = "tabletop"  # the world whose users answer in ivg_user / hri when records name none


def register(name: str, module: str) -> None:
    """Adds (or replaces) a world: `module` is the dotted path of its evaluation parts."""
    WORLDS[name] = module


def load(name: str) -> ModuleType:
    """The evaluation module of the world `name` (KeyError naming the known worlds)."""
    if name not in WORLDS:
        raise KeyError(f"unknown world {name!r}; known: {sorted(WORLDS)}")
    return importlib.import_module(WORLDS[name])


def name_of(records: Sequence[Any]) -> str | None:
    """The world every record names (`meta["world"]`), or None when they name none, several or an
    unregistered one."""
    names = {r.meta.get("world") if isinstance(r.meta, dict) else None for r in records}
    if len(names) != 1:
        return None
    (name,) = names
    return name if name in WORLDS else None


def of_records(records: Sequence[Any]) -> ModuleType | None:
    """The evaluation module of the records' world (`name_of`), or None."""
    name = name_of(records)
    return load(name) if name else None


def user_world(records: Sequence[Any]) -> ModuleType:
    """The world whose scripted users answer these records' games: theirs, else SCRIPTED_USER_WORLD's
    (which then says why the records cannot have one)."""
    return load(name_of(records) or SCRIPTED_USER_WORLD)
