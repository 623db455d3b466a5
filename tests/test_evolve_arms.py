"""analysis/evolve_arms.py: arms side by side and paired differences over the same games."""

import json
import os

import pytest

from analysis import evolve_arms


def _run(d, successes, seed=None):  # successes[k] = per-game success of round k's test IVG games
    rounds = []
    for k, s in enumerate(successes):
        os.makedirs(d / f"r{k}" / "eval")
        with open(d / f"r{k}" / "eval" / "test.ivg_games.jsonl", "w") as f:
            for i, ok in enumerate(s):
                f.write(json.dumps({"record": f"r{i // 2}", "success": ok}) + "\n")  # two games a record
        rounds.append({"round": k, "ivg": sum(s) / len(s), "val_mt_vg": 0.5})
    (d / "report.json").write_text(json.dumps({"rounds": rounds}))
    if seed is not None:
        (d / "evolve_config.json").write_text(json.dumps({"seed": seed}))
    return str(d)


def test_paired_differences_and_seeds(tmp_path, capsys):
    a = _run(tmp_path / "a", [[1, 0, 0, 1], [1, 1, 0, 1]])
    b = _run(tmp_path / "b", [[1, 0, 0, 1], [1, 1, 1, 1]])
    out = tmp_path / "arms.md"
    assert evolve_arms.main([f"x={a}", f"y={b}", f"y={a}", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| x | 1 | R1 | 50.0 |  | 75.0 |" in text
    assert "| y | 2 | R1 | 50.0 (50.0-50.0) |  | 87.5 (75.0-100.0) |" in text  # mean (range) over seeds
    # b's R1 - R0: games 2 and 3 flip to won: +50 points, SE = std([0, 1, 1, 0]) / 2
    assert "| y | b | R1 - R0 | +50.0 +- 28.9 (4) |" in text
    assert "| y | b | R1 - a R1 | +25.0 +- 25.0 (4) |" in text
    with pytest.raises(SystemExit):
        evolve_arms.main([f"z={tmp_path}"])  # no report.json
    assert "no report.json" in capsys.readouterr().err


def test_arms_pair_with_the_first_arms_run_of_the_same_seed(tmp_path):
    x0 = _run(tmp_path / "x0", [[1, 0, 0, 1], [1, 0, 0, 1]], seed=0)
    x1 = _run(tmp_path / "x1", [[0, 0, 0, 0], [0, 0, 0, 0]], seed=1)
    y1 = _run(tmp_path / "y1", [[0, 0, 0, 0], [1, 1, 0, 0]], seed=1)
    y2 = _run(tmp_path / "y2", [[1, 1, 1, 1], [1, 1, 1, 1]], seed=2)
    out = tmp_path / "arms.md"
    assert evolve_arms.main([f"x={x0}", f"x={x1}", f"y={y1}", f"y={y2}", "--out", str(out)]) == 0
    text = out.read_text()
    assert "| y | y1 | R1 - x1 R1 | +50.0 +- 28.9 (4) |" in text  # seed 1 against seed 1, not x0
    assert "| y | y2 | R1 - x0 R1 | +50.0 +- 28.9 (4) |" in text  # no seed 2 in x: its first run
    assert "| x | x1 | R1 - x" not in text  # the first arm's own seed-1 run is its own base: no row
