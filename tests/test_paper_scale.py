"""The paper-scale path on tiny real-format files: self-play streamed straight from SA-1B / OpenImages files
(sharded, resumed, the same games as from the converted record file), and launch/paper_scale.sh --smoke."""

import json
import os
import subprocess

import pytest

from data_pipelines import records as rec_lib
from data_pipelines.samples import write_samples
from sinvig_jax import selfplay
from tests.conftest import persistent_compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _games(path):
    key = lambda r: (r.meta["pool"]["index"], r.image_id, r.target, r.request, tuple(r.turns))  # noqa: E731
    return sorted(map(key, rec_lib.read_records(path)))


def test_selfplay_streams_sa1b_and_openimages_by_shard_and_resumes(tiny_checkpoint, tmp_path, capsys):
    with persistent_compile_cache(str(tmp_path / "jax_cache")):  # each run loads the programs the first compiled
        _streams(tiny_checkpoint, tmp_path, capsys)


def _streams(tiny_checkpoint, tmp_path, capsys):
    files = write_samples(str(tmp_path / "raw"), n_images=6)
    oi = f"openimages:{files['openimages_csv']},{files['openimages_classes']}:{files['openimages_images']}"
    specs = ["--pool", f"sa1b:{files['sa1b']}", "--pool", oi]

    def _run(out, *extra):
        code = selfplay.main(["--checkpoint", tiny_checkpoint, "--out", str(out), "--chunk", "3", "--min_iou", "-1",
                              "--no_progress", "--no_caption", "--sa1b_max_boxes", "2", *extra])
        return code, capsys.readouterr()

    # two hosts, one after the other here: each plays its shard of the one stable index
    out = tmp_path / "sharded"
    for s in (0, 1):
        code, io = _run(out, *specs, "--num_shards", "2", "--shard", str(s))
        assert code == 0, io.err
    assert selfplay.main(["--out", str(out), "--merge"]) == 0
    summary = json.loads(capsys.readouterr().out)
    # 6 SA-1B images (2 units) + 6 OpenImages: every image one game (the random model keeps all with --min_iou -1)
    assert (summary["records"], summary["games"], summary["kept"], summary["pool_rejected"]) == (12, 12, 12, 0)
    run = json.loads((out / "run.json").read_text())
    assert run["pool_name"] == "sa1b+openimages" and run["pool_records"] == 12
    assert run["pool"]["pools"][0]["filters"]["max_boxes"] == 2
    assert sorted(json.loads((out / selfplay.POOL_COUNTS_FILE).read_text()).values()) == [3, 3, 6]
    merged = rec_lib.read_records(out / "selfplay_r1.arrayrecord")
    recs = list(merged)
    assert {r.meta["pool"]["source"] for r in recs} == {"sa1b", "openimages"}
    assert all(len(r.boxes) <= 2 for r in recs if r.meta["pool"]["source"] == "sa1b")
    assert {r.labels[0] for r in recs if r.meta["pool"]["source"] == "sa1b"} == {"object"}

    # a lost chunk is replayed alone, from the stream, to the same records; other filters are refused
    one = tmp_path / "one"
    code, io = _run(one, *specs)
    assert code == 0, io.err
    assert _games(one / "selfplay_r1.arrayrecord") == _games(out / "selfplay_r1.arrayrecord")  # 1 shard = 2 shards
    first = (one / "selfplay_r1.arrayrecord").read_bytes()
    os.remove(one / "parts" / "selfplay_r1-s000of001-c000001.arrayrecord")
    os.remove(one / "selfplay_r1.arrayrecord")
    code, io = _run(one, *specs)
    assert code == 0 and json.loads(io.out)["this_run"]["games"] == 3, io.err
    assert (one / "selfplay_r1.arrayrecord").read_bytes() == first
    code, io = _run(one, *specs, "--sa1b_min_area_frac", "0.05")
    assert code == 2 and "min_area_frac" in io.err

    # a wrong image root is named, not played as an empty pool
    code, io = _run(tmp_path / "bad", "--pool", f"openimages:{files['openimages_csv']}:{tmp_path / 'raw'}")
    assert code == 2 and "not one image of chunk 0" in io.err and "image file not found" in io.err


def _smoke(tmp_path, steps):
    env = {**os.environ, "SMOKE_DIR": str(tmp_path / "smoke"), "SMOKE_STEPS": steps}
    done = subprocess.run(["bash", "launch/paper_scale.sh", "--smoke"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=3600)
    assert done.returncode == 0, done.stderr[-4000:]
    assert [line.split(":")[0] for line in done.stderr.splitlines() if line.startswith("step ")] == \
        [f"step {s}" for s in steps.split()]
    return tmp_path / "smoke"


def test_paper_scale_smoke_script_to_r0_selfplay_and_polish(tmp_path):
    """launch/paper_scale.sh --smoke up to polishing: every converter on its real-format files, the tokenizer,
    R0 with configs/sinvig_huge.py's options at a tiny size, self-play streamed from SA-1B + OpenImages on two
    shards and merged, polishing with the identity LLM."""
    s = _smoke(tmp_path, "samples convert tokenizer r0 selfplay polish")
    raw, records = s / "raw", s / "records"
    counts = {"invig_train": len((raw / "invig" / "invig_train.jsonl").read_text().splitlines()),
              "visdial_train": len(json.loads((raw / "visdial" / "visdial_1.0_train.json").read_text())
                                   ["data"]["dialogs"])}
    for name, n in counts.items():  # every example of the raw files became a record
        assert len(list(rec_lib.read_records(records / f"{name}.arrayrecord"))) == n
    assert (records / "tokenizer.model").exists() and (s / "r0" / "checkpoints").is_dir()
    sp = json.loads((s / "r1_selfplay" / "summary.json").read_text())
    run = json.loads((s / "r1_selfplay" / "run.json").read_text())
    assert run["num_shards"] == 2 and run["pool_name"] == "sa1b+openimages"
    assert sp["chunks_done"] == sp["chunks_total"] and sp["records"] == run["pool_records"] == 16
    kept = list(rec_lib.read_records(s / "r1_selfplay" / "selfplay_r1.arrayrecord"))
    assert len(kept) == sp["kept"] == 16 and {r.meta["pool"]["source"] for r in kept} == {"sa1b", "openimages"}
    polished = list(rec_lib.read_records(s / "r1_polish" / "polished_r1.arrayrecord"))
    assert len(polished) == 8 and all(r.source == "selfplay_r1" for r in polished)


@pytest.mark.slow
def test_paper_scale_smoke_script_full_chain(tmp_path):
    """launch/paper_scale.sh --smoke end to end: the above, the pool converted into one record file (two SA-1B
    shards and OpenImages, concatenated) and the evolve loop's round R1 from that R0 (several minutes)."""
    s = _smoke(tmp_path, "samples convert tokenizer r0 selfplay polish pool evolve")
    report = json.loads((s / "evolve" / "report.json").read_text())
    assert [r["round"] for r in report["rounds"]] == [0, 1] and report["rounds"][1]["data"]["generated"] > 0
    assert len(list(rec_lib.read_records(s / "records" / "pool_sa1b_openimages.arrayrecord"))) == 16
