"""analysis/role_swaps.py: the rows of an evaluate --crossval run and their paired differences."""

from __future__ import annotations

import json

from analysis import role_swaps


def _write(tmp_path, successes: dict[str, list[int]]) -> str:
    """A result whose own assignment is all-B and whose crossval entries are the other keys."""
    stem = tmp_path / "roles"
    roles = {"AAA": ("a", "a", "a"), "BAA": ("b", "a", "a"), "BBB": ("b", "b", "b")}

    def describe(k):
        return {r: {"path": f"ck/{c}"} for r, c in zip(role_swaps.ROLES, roles[k], strict=True)}

    def games(path, wins):
        with open(path, "w") as f:
            for i, w in enumerate(wins):
                f.write(json.dumps({"record": f"r{i}", "success": bool(w), "num_turns": 1 + i % 2}) + "\n")

    games(f"{stem}.ivg_games.jsonl", successes["BBB"])
    entries = []
    for i, k in enumerate(("AAA", "BAA")):
        games(f"{stem}.crossval{i}.ivg_games.jsonl", successes[k])
        entries.append({"roles": describe(k), "ivg": {"success_rate": 0.0}})
    with open(f"{stem}.json", "w") as f:
        json.dump({"roles": describe("BBB"), "sections": {"ivg": {}}, "crossval": {"entries": entries}}, f)
    return f"{stem}.json"


def test_rows_and_paired_differences_against_the_first_crossval_entry(tmp_path, capsys):
    path = _write(tmp_path, {"AAA": [1, 0, 0, 1], "BAA": [1, 1, 0, 1], "BBB": [0, 0, 0, 1]})
    assert role_swaps.main([path, "--name", "R0=ck/a", "--name", "R2=ck/b"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[2] == "| R2 | R2 | R2 | 25.0 | 1.50 | -25.0 +- 25.0 (4 games) |"
    assert lines[3] == "| R0 | R0 | R0 | 50.0 | 1.50 | (base) |"
    assert lines[4] == "| R2 | R0 | R0 | 75.0 | 1.50 | +25.0 +- 25.0 (4 games) |"


def test_a_run_without_games_is_an_error(tmp_path, capsys):
    path = tmp_path / "empty.json"
    path.write_text(json.dumps({"sections": {}}))
    assert role_swaps.main([str(path)]) == 2
    assert "holds no IVG games" in capsys.readouterr().err
