"""The self-evolution loop: config checks on resume, stages that run once, the round's mixture and
training config, the report; and (slow) the whole smoke run R0 -> R2 with a kill -9 and a resume."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from configs import evolve_tabletop
from data_pipelines import records as rec_lib
from sinvig_jax.evolve import loop, report


def _rec(i, source="selfplay_r1", request="give me the cup"):
    return rec_lib.Record(image=b"", width=24, height=16, image_id=f"g{i}", boxes=[[1, 1, 9, 9]], labels=["cup"],
                          target=0, request=request, turns=[("is it red?", "yes.")], source=source)


def test_check_config_refuses_another_config_but_not_more_rounds(tmp_path):
    c = evolve_tabletop.get_config("smoke")
    loop.check_config(str(tmp_path), c)
    c.rounds = 5  # extending the run is a resume
    loop.check_config(str(tmp_path), c)
    with open(tmp_path / "evolve_config.json") as f:  # a run begun before a switch was removed resumes
        stored = json.load(f)
    stored["train"]["data"]["hflip"] = 0.0
    with open(tmp_path / "evolve_config.json", "w") as f:
        json.dump(stored, f)
    loop.check_config(str(tmp_path), c)
    with open(tmp_path / "evolve_config.json") as f:  # ... and one begun before a field was added
        stored = json.load(f)
    del stored["train"]["data"]["tfds_data_dir"]
    with open(tmp_path / "evolve_config.json", "w") as f:
        json.dump(stored, f)
    c.train.data.tfds_data_dir = "elsewhere"  # not the default: a difference
    with pytest.raises(loop.EvolveError, match=r"train.data.tfds_data_dir: None there, 'elsewhere' now"):
        loop.check_config(str(tmp_path), c, defaults=evolve_tabletop.get_config("smoke"))
    c.train.data.tfds_data_dir = ""  # the default: no difference
    loop.check_config(str(tmp_path), c, defaults=evolve_tabletop.get_config("smoke"))
    c.polish.max_games = 7
    c.train.optim.lr = 1.0
    with pytest.raises(loop.EvolveError, match=r"polish.max_games: 4 there, 7 now.*train.optim.lr"):
        loop.check_config(str(tmp_path), c)


def test_stage_runs_once_and_keeps_its_result(tmp_path):
    calls = []
    fn = lambda: calls.append(1) or {"x": 3}  # noqa: E731
    assert loop.stage(str(tmp_path), "s", fn)["x"] == 3
    assert loop.stage(str(tmp_path), "s", fn)["x"] == 3 and len(calls) == 1
    with open(tmp_path / "s.done.json") as f:
        assert json.load(f)["x"] == 3


def test_mix_round_links_the_world_and_takes_the_polished_games_first(tmp_path):
    world = tmp_path / "world"
    for name, n in (("train", 40), ("refer", 20), ("twins", 10), ("val", 5)):
        rec_lib.write_records(world / f"{name}.arrayrecord", [_rec(i, name) for i in range(n)])
    sp = tmp_path / "sp.arrayrecord"
    rec_lib.write_records(sp, [_rec(i) for i in range(6)])
    po = tmp_path / "po.arrayrecord"
    rec_lib.write_records(po, [_rec(i, request="could you hand me the cup") for i in range(4)])
    c = evolve_tabletop.get_config()
    c.round.min_steps, c.train.data.batch_size = 1, 2
    w = {"dir": str(world), "tokenizer": str(world / "tok.model")}
    mix = loop.mix_round(c, w, str(tmp_path / "run"), 1, {"path": str(sp)}, {"path": str(po), "counts": {"games": 4}})
    gen = list(rec_lib.read_records(mix["dir"] + "/gen_r1.arrayrecord"))
    assert [r.request for r in gen] == ["could you hand me the cup"] * 4 + ["give me the cup"] * 2
    assert [r.image_id for r in gen] == ["g0", "g1", "g2", "g3", "g4", "g5"]
    assert mix["mixture"] == {"train": 0.1, "refer": 0.1, "twins": 0.1, "gen_r1": 1.0}
    assert mix["steps"] == int(np.ceil((6 + 0.1 * 70) / 2))
    val = mix["dir"] + "/val.arrayrecord"
    assert os.path.islink(val) and len(rec_lib.RecordReader(val)) == 5
    # round 2 mixes round 1's data at the other sources' rate; HO keeps the dialogue sources only
    c.data_mode = "HO"
    mix2 = loop.mix_round(c, w, str(tmp_path / "run"), 2, {"path": str(sp)}, None)
    assert mix2["mixture"] == {"train": 0.1, "twins": 0.1, "gen_r1": 0.1, "gen_r2": 1.0}
    t = loop.round_train_config(c, w, mix2, "R1DIR")
    assert t.train.init_from == "R1DIR" and t.train.total_steps == mix2["steps"] and t.optim.lr == 5e-4
    assert t.data.tasks.detection == 0.0 and "refer" not in t.data.source_tasks and t.data.dir == mix2["dir"]
    # the Oracle's tasks kept off the self-play data: each gen_rK source trains the other tasks only
    c.round.generated_skip_tasks = ("oracle_answer", "oracle_request")
    t = loop.round_train_config(c, w, mix2, "R1DIR")
    for name in ("gen_r1", "gen_r2"):
        assert set(t.data.source_tasks[name]) == set(dict(t.data.tasks)) - {"oracle_answer", "oracle_request"}
    assert "train" not in t.data.source_tasks  # the world's dialogues still train the Oracle
    c.round.generated_skip_tasks = ("oracle",)
    with pytest.raises(loop.EvolveError, match="generated_skip_tasks"):
        loop.round_train_config(c, w, mix2, "R1DIR")
    c.round.generated_skip_tasks = ()
    # the steps-only control: no generated data at all, the other sources at their rate, min_steps
    c.data_mode, c.round.min_steps = "HE", 7
    ctl = loop.mix_round(c, w, str(tmp_path / "ctl"), 2, None, None)
    assert ctl["mixture"] == {"train": 0.1, "refer": 0.1, "twins": 0.1} and ctl["generated"] == 0
    assert ctl["steps"] == 7 and not [n for n in os.listdir(ctl["dir"]) if n.startswith("gen_")]


def _eval_json(path, **srs):
    sections = {k: {"success_rate": v} for k, v in srs.items()}
    if "hri" in srs:
        sections["hri"].update(per_subset={"scene": 0.5, "human": 0.4, "language": 0.3},
                               per_style={"terse": {"success_rate": 0.6}, "formal": {"success_rate": 0.2}})
        sections["hri"]["per_subset"] = {k: {"success_rate": v} for k, v in sections["hri"]["per_subset"].items()}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"sections": sections}, f)


def test_report_reads_every_round_and_draws_the_plot(tmp_path):
    for k, (v, i) in enumerate(((0.70, 0.50), (0.74, 0.58))):
        _eval_json(tmp_path / f"r{k}/eval/val.json", mt_vg=v)
        _eval_json(tmp_path / f"r{k}/eval/test.json", mt_vg=v - 0.01, ivg=i, ivg_user=i + 0.05)
        _eval_json(tmp_path / f"r{k}/eval/hri.json", hri=0.4 + k / 10)
    loop.stage(str(tmp_path / "r1"), "mix", lambda: {"sizes": {"gen_r1": 9}, "steps": 12, "generated": 9})
    with open(tmp_path / "r1/eval/test.json") as f:  # a split too small to rank candidates: no retrieval
        test = json.load(f)
    test["sections"]["mt_vqg"] = {"text": {"CIDEr": 0.5}, "retrieval": None}
    with open(tmp_path / "r1/eval/test.json", "w") as f:
        json.dump(test, f)
    c = evolve_tabletop.get_config("smoke")
    c.rounds = 1
    data = report.write(str(tmp_path), c)
    assert data["rounds"][1]["mt_vqg"] == {"CIDEr": 0.5, "R@1": None, "R@5": None, "mean_rank": None}
    assert [r["ivg"] for r in data["rounds"]] == [0.50, 0.58] and data["rounds"][1]["hri_formal"] == 0.2
    md = (tmp_path / "report.md").read_text()
    assert "| R1 | 74.0 | 73.0 | 58.0 | 63.0 | 50.0 | 20.0 |" in md and "| 9 | 12 |" in md
    assert (tmp_path / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- the whole loop ------------------------------------------------------------------------------------


def _evolve(workdir, *extra):
    return [sys.executable, "-m", "sinvig_jax.evolve", "--config", "configs/evolve_tabletop.py:smoke",
            "--workdir", str(workdir), *extra]


@pytest.mark.slow
def test_smoke_run_r0_to_r2_survives_kill_9_and_refuses_a_changed_config(tmp_path):
    env = {**os.environ, "SINVIG_SYSTEM_MALLOC": "1"}
    w = tmp_path / "evolve"
    proc = subprocess.Popen(_evolve(w), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 3600
    while not (w / "r1" / "selfplay.done.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)  # in round 1, after its self-play
    proc.wait()
    done = subprocess.run(_evolve(w), env=env, capture_output=True, text=True, timeout=3600)
    assert done.returncode == 0, done.stderr[-3000:]
    data = json.loads((w / "report.json").read_text())
    assert [r["round"] for r in data["rounds"]] == [0, 1, 2]
    for r in data["rounds"]:
        assert r["val_mt_vg"] is not None and r["ivg"] is not None and r["hri"] is not None
    assert data["rounds"][2]["data"]["mixture"]["gen_r1"] == 0.1 and (w / "report.png").exists()
    with open(w / "r1" / "selfplay.done.json") as f:  # the kill did not make it redo the finished stage
        assert json.load(f)["kept"] >= 0
    bad = subprocess.run(_evolve(w, "--config.polish.max_games=3"), env=env, capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "polish.max_games: 4 there, 3 now" in bad.stderr


def test_paper_scale_config_keeps_the_huge_model_and_its_smoke_the_options():
    from configs import evolve_huge
    from sinvig_jax.llm import make as make_llm

    c = evolve_huge.get_config()
    assert c.train.model.d_model == 1280 and c.train.optim.name == "adam" and c.world_size == "none"
    assert c.polish.llm.startswith("openai:") and make_llm(c.polish.llm).name.startswith("openai:")
    s = evolve_huge.get_config("smoke")
    assert s.train.model.d_model == 32 and s.train.model.scan and s.train.model.remat
    assert s.train.optim.name == "adam" and s.train.optim.schedule == "polynomial" and s.polish.llm == "identity"
    with pytest.raises(loop.EvolveError, match="config.world"):
        c.world = "/nonexistent/records"
        loop.ensure_world(c, "/tmp")


@pytest.mark.slow
def test_paper_scale_smoke_runs_a_round(tmp_path):
    cmd = [sys.executable, "-m", "sinvig_jax.evolve", "--config", "configs/evolve_huge.py:smoke",
           "--workdir", str(tmp_path / "huge"), "--config.rounds=1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    assert done.returncode == 0, done.stderr[-3000:]
    rounds = json.loads((tmp_path / "huge" / "report.json").read_text())["rounds"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["test_mt_vg"] is not None
