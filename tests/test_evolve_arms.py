"""analysis/evolve_arms.py: arms side by side and paired differences over the same games."""

import json
import os

import pytest

from analysis import evolve_arms


def _run(d, successes):  # successes[k] = per-game success of round k's test IVG games
    rounds = []
    for k, s in enumerate(successes):
        os.makedirs(d / f"r{k}" / "eval")
        with open(d / f"r{k}" / "eval" / "test.ivg_games.jsonl", "w") as f:
            for i, ok in enumerate(s):
                f.write(json.dumps({"record": f"r{i // 2}", "success": ok}) + "\n")  # two games a record
        rounds.append({"round": k, "ivg": sum(s) / len(s), "val_mt_vg": 0.5})
    (d / "report.json").write_text(json.dumps({"rounds": rounds}))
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
