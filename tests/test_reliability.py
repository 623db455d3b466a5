"""Reliability (issue 46): no poisoned checkpoint, no silent corruption, no endless run, one clear error for
every bad input. Each test names the defect it guards; the bad-input corpus (`bad_inputs`) runs every entry
point's main() on inputs a hostile user or a crash leaves, and wants one `error: ...` line naming the file or
key, exit 2 and no traceback. benchmarks/chaos.py prints the corpus as a table and runs the SIGKILL chaos."""

from __future__ import annotations

import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest
from PIL import Image

from data_pipelines import records as rec_lib
from sinvig_jax import checkpoint as ckpt_lib
from sinvig_jax import cli, train
from sinvig_jax.metric_writers import drop_rows_after, read_jsonl
from tests.conftest import persistent_compile_cache, tiny_train_config


def losses(workdir) -> list[tuple[int, float]]:
    """(step, loss) of every loss row of metrics.jsonl, in file order (repeats kept)."""
    return [(r["step"], r["loss"]) for r in read_jsonl(os.path.join(workdir, "metrics.jsonl")) if "loss" in r]


def finite(tree) -> bool:
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """Every `train` call jits its own step: the persistent cache loads the module's one program."""
    with persistent_compile_cache(str(tmp_path_factory.mktemp("jax_cache"))):
        yield


@pytest.fixture(scope="module")
def full_run(tiny_world, tmp_path_factory, compile_cache):
    """(config, workdir) of 4 uninterrupted steps, a checkpoint and a log row after each."""
    cfg = tiny_train_config(tiny_world, total_steps=4, log_every=1, ckpt_every=1, eval_every=0, keep_ckpts=4)
    work = str(tmp_path_factory.mktemp("full"))
    train.train(cfg, work)
    return cfg, work


# -- defects 1 and 10: a diverging update never reaches a checkpoint; a resumed run logs each step once ------


def test_diverging_update_is_kept_out_of_the_checkpoint_and_the_workdir_resumes(full_run, tmp_path):
    cfg, full = full_run
    work = tmp_path / "w"
    shutil.copytree(full, work)
    for step in (3, 4):  # the run as a kill before the step-3 save left it: rows of steps 3 and 4 logged
        shutil.rmtree(work / "checkpoints" / str(step))
    with open(work / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "loss": 1.0')  # and a row the kill cut short
    _, at2, _ = ckpt_lib.load_for_inference(str(work))
    bad = cfg.copy_and_resolve_references()
    bad.optim.lr = float("inf")
    with pytest.raises(train.NonFiniteLossError, match=r"at or before step 3 .*the last checkpoint \(step 2\) is "
                                                       r"intact and resumes"):
        train.train(bad, str(work))
    _, variables, step = ckpt_lib.load_for_inference(str(work))
    assert step == 2 and finite(variables)  # nothing of the diverged update was saved (was: step 3, NaN)
    jax.tree.map(np.testing.assert_array_equal, variables, at2)
    train.train(cfg, str(work))  # resumes from step 2 to the uninterrupted run's losses, each step once
    assert [s for s, _ in losses(work)] == [1, 2, 3, 4]
    np.testing.assert_allclose([v for _, v in losses(work)], [v for _, v in losses(full)], rtol=1e-6)


@pytest.mark.slow  # its own compiles; the lr=inf test above covers the same guard in the default suite
def test_step_keeps_the_old_state_when_the_new_weights_overflow():
    """lr=1e30: the loss and gradients at the old weights are finite, the new weights (~1e30) are not usable."""
    from sinvig_jax import optim
    from sinvig_jax.models import build_model
    from tests.test_train import synthetic_batches, tiny_config

    config = tiny_config(data=1, fsdp=1)
    config.optim.update(lr=1e30, clip_norm=0.0)
    model = build_model(config.model)
    tx, schedule = optim.make_optimizer(config.optim, 10)
    state = jax.jit(lambda r: train.init_state(model, tx, config, r))(jax.random.key(0))
    step = jax.jit(train.make_train_step(model, tx, schedule, config))
    first, second = synthetic_batches(2)
    state, _ = step(state, first)  # the warmup's step 0 has lr 0
    new, m = step(state, second)
    assert np.isfinite(float(m["loss"])) and np.isfinite(float(m["grad_norm"]))
    assert int(new.nonfinite) == 1 and int(new.step) == 2
    jax.tree.map(np.testing.assert_array_equal, new.params, state.params)
    jax.tree.map(np.testing.assert_array_equal, new.opt_state, state.opt_state)


def test_drop_rows_after_rewrites_atomically(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"step": s, "loss": s / 10}) + "\n" for s in (1, 2, 2, 3)) + '{"step": 4')
    assert drop_rows_after(str(path), 2) == 2
    assert [r["step"] for r in read_jsonl(str(path))] == [1, 2, 2]
    assert drop_rows_after(str(path), 2) == 0 and drop_rows_after(str(tmp_path / "none.jsonl"), 0) == 0
    assert os.listdir(tmp_path) == ["metrics.jsonl"]


# -- defect 4: 0 means off for the log and checkpoint intervals ---------------------------------------------


def test_zero_log_and_checkpoint_intervals_mean_the_last_step_only(full_run, tmp_path):
    cfg, _ = full_run
    cfg = cfg.copy_and_resolve_references()
    cfg.train.update(total_steps=2, log_every=0, ckpt_every=0)
    train.train(cfg, str(tmp_path / "w"))
    assert [s for s, _ in losses(tmp_path / "w")] == [2]
    assert sorted(os.listdir(tmp_path / "w" / "checkpoints")) == ["2"]
    cfg.train.ckpt_every = -1
    with pytest.raises(ValueError, match=r"train.ckpt_every must be a whole number of steps >= 0"):
        train.train(cfg, str(tmp_path / "w2"))


# -- defect 2: checkpoints carry checksums that every load verifies -----------------------------------------


def _swap_state(dst: str, src: str) -> None:
    """Replaces dst's step-1 array files by src's: orbax reads them without complaint."""
    d, s = (os.path.join(w, "checkpoints", "1", "state") for w in (dst, src))
    shutil.rmtree(d)
    shutil.copytree(s, d)


def _state(variables, mu_scale: float = 1.0) -> dict:
    params = jax.tree.map(np.asarray, variables["params"])
    return {"step": np.int32(1), "params": params, "batch_stats": {}, "nonfinite": np.int32(0),
            "opt_state": {"mu": jax.tree.map(lambda x: x * mu_scale, params)}}


def test_changed_array_files_are_an_error_naming_the_entry(tiny_inference_init, tmp_path, caplog):
    config, init = tiny_inference_init
    variables = init(0)
    works = {}
    for name, state in (("a", _state(variables)), ("params", _state(init(1))), ("opt", _state(variables, 2.0))):
        works[name] = str(tmp_path / name)
        ck = ckpt_lib.Checkpointer(works[name], keep=1)
        ck.save(1, state, {"pos": 1}, config)
        ck.close()
    damaged = str(tmp_path / "damaged")
    shutil.copytree(works["a"], damaged)
    _swap_state(damaged, works["params"])  # other weights under the same digests: chat answered garbage
    with pytest.raises(ckpt_lib.CheckpointCorruptError, match=r"checkpoint .*damaged/checkpoints/1: array "
                                                              r"\S+ does not match the checksum"):
        ckpt_lib.load_for_inference(damaged)
    # the optimiser state, as train's resume reads it
    shutil.rmtree(damaged)
    shutil.copytree(works["a"], damaged)
    _swap_state(damaged, works["opt"])
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype,
                                                           sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0])),
                            _state(variables))
    ck = ckpt_lib.Checkpointer(damaged)
    with pytest.raises(ckpt_lib.CheckpointCorruptError, match=r"array opt_state/mu/.* does not match the checksum"):
        ck.restore(1, abstract)
    ck.close()
    ck = ckpt_lib.Checkpointer(works["a"])
    _, data = ck.restore(1, abstract)  # an intact one restores and verifies
    ck.close()
    assert data == {"pos": 1}
    # a checkpoint from before the checksums still loads, with a warning
    shutil.rmtree(os.path.join(works["a"], "checkpoints", "1", "digests"))
    _, got, _ = ckpt_lib.load_for_inference(works["a"])
    jax.tree.map(np.testing.assert_array_equal, got["params"], variables["params"])
    assert "has no checksums" in caplog.text


# -- defects 5 and 9: truncated record files are named; killed writers' temp files go -----------------------


def _truncated(src: str, dst, keep: float = 0.5) -> str:
    data = open(src, "rb").read()
    with open(dst, "wb") as f:
        f.write(data[:int(len(data) * keep)])
    return str(dst)


def test_truncated_record_file_is_an_error_naming_it(tiny_world, tokenizer, tmp_path):
    from sinvig_jax import input_pipeline

    bad = _truncated(os.path.join(tiny_world["dir"], "val.arrayrecord"), tmp_path / "train.arrayrecord")
    with pytest.raises(rec_lib.RecordFileError, match=rf"record file {bad} is truncated or corrupt"):
        rec_lib.RecordReader(bad)
    cfg = tiny_train_config(tiny_world)
    cfg.data.dir = str(tmp_path)
    cfg.data.mixture = {"train": 1.0}
    with pytest.raises(rec_lib.RecordFileError, match=rf"record file {bad} is truncated"):
        input_pipeline.make_train_iterator(cfg, tokenizer)


def test_stale_temp_files_of_killed_writers_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    path = tmp_path / "x.arrayrecord"
    stale, live = tmp_path / f"x.arrayrecord.tmp-{dead.pid}", tmp_path / f"x.arrayrecord.tmp-{os.getppid()}"
    other = tmp_path / f"y.arrayrecord.tmp-{dead.pid}"
    for p in (stale, live, other):
        p.write_bytes(b"partial")
    rec_lib.write_records(path, [])
    assert sorted(os.listdir(tmp_path)) == sorted([path.name, live.name, other.name])
    from sinvig_jax import chunked

    (tmp_path / f"run.json.tmp-{dead.pid}").write_text("{")
    chunked.write_json(str(tmp_path / "run.json"), {"a": 1})
    assert not (tmp_path / f"run.json.tmp-{dead.pid}").exists()


# -- defect 3: a mixture source with no valid record is an error, not an endless run ------------------------


def _error_within(it, batches: int = 100, timeout_s: float = 60.0) -> BaseException | None:
    """The exception `batches` next(it) calls raise (None if none does), run in a thread so that an endless
    skip loop fails the test instead of hanging it."""
    out: dict = {}

    def run():
        try:
            for _ in range(batches):
                next(it)
        except BaseException as e:  # noqa: BLE001 (handed to the test)
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive(), f"neither {batches} batches nor an error after {timeout_s} s"
    return out.get("error")


@pytest.mark.parametrize("mixture", [{"unlabeled": 1.0}, {"train": 1.0, "unlabeled": 1.0}])
def test_source_without_a_valid_record_is_an_error_naming_it(tiny_world, tokenizer, mixture):
    from sinvig_jax import input_pipeline

    cfg = tiny_train_config(tiny_world)
    cfg.data.mixture = {**dict.fromkeys(cfg.data.mixture, 0.0), **mixture}  # the others off
    it = input_pipeline.make_train_iterator(cfg, tokenizer)
    try:
        err = _error_within(it)
    finally:
        it.close()
    assert isinstance(err, input_pipeline.NoValidRecordError), err
    assert "mixture source 'unlabeled'" in str(err) and "data.mixture.unlabeled=0" in str(err)
    assert "all of its 12 records were skipped" in str(err)


# -- defect 8: an interrupted regeneration leaves a world --update rewrites ---------------------------------


def test_interrupted_regeneration_is_stale_for_update(tmp_path, monkeypatch):
    from data_pipelines.tabletop import WorldConfig, generate, write_dataset

    cfg = WorldConfig.small(n_train=6, n_val=3, n_test=3, n_unlabeled=2, n_hri_per_subset=1, n_refer=2)
    out = str(tmp_path / "world")
    write_dataset(out, cfg, progress=False)
    assert generate.stale_splits(out, cfg) == []
    real = rec_lib.write_records

    def killed_at_val(path, records):
        if os.path.basename(path) == "val.arrayrecord":
            raise KeyboardInterrupt  # the kill, after train and its twins were written with seed 1
        return real(path, records)

    monkeypatch.setattr(rec_lib, "write_records", killed_at_val)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(out, cfg.replace(seed=1), progress=False)
    monkeypatch.setattr(rec_lib, "write_records", real)
    assert "train" in generate.stale_splits(out, cfg)  # was: [] ("up to date") over seed-1 train and twins
    assert "train" in generate.stale_splits(out, cfg.replace(seed=1))
    # the same for a partial rewrite: the splits it was writing are no longer vouched for
    write_dataset(out, cfg, progress=False)
    monkeypatch.setattr(rec_lib, "write_records", killed_at_val)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(out, cfg.replace(n_train=5), splits=["train", "val"], progress=False)
    monkeypatch.setattr(rec_lib, "write_records", real)
    assert generate.stale_splits(out, cfg) == ["train", "val"]


# -- defect 11: the RefCOCO refs pickle is read without running code ----------------------------------------


class _Payload:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_refs_pickle_that_would_run_code_is_refused(tmp_path):
    from data_pipelines import refcoco

    marker = tmp_path / "ran"
    path = tmp_path / "refs(unc).p"
    path.write_bytes(pickle.dumps([{"ref_id": 1, "x": _Payload(str(marker))}], protocol=2))
    with pytest.raises(refcoco.UnsafePickleError, match=r"refs\(unc\).p asks to build posix.system"):
        refcoco.load_refs(path)
    assert not marker.exists()
    plain = [{"ref_id": 1, "sentences": [{"sent": "cup", "tokens": ["cup"]}], "split": "train", "bbox": (1.0, 2)}]
    path.write_bytes(pickle.dumps(plain, protocol=2))
    assert refcoco.load_refs(path) == plain
    path.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match=r"is not a readable refs pickle"):
        refcoco.load_refs(path)


# -- defects 6 and 7, and one error style: the bad-input corpus ---------------------------------------------


def _noise_png(path) -> str:
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (24, 32, 3), np.uint8)).save(path)
    return str(path)


def _damaged_checkpoints(good: str, root) -> dict[str, str]:
    """Copies of the tiny checkpoint, each damaged as a crash or a bad copy leaves one."""
    out = {}

    def copy(name: str) -> str:
        out[name] = str(root / name)
        shutil.copytree(good, out[name])
        steps = [d for d in os.listdir(os.path.join(out[name], "checkpoints")) if d.isdigit()]
        return os.path.join(out[name], "checkpoints", max(steps, key=int))  # the latest step, which load reads

    out["missing"] = str(root / "missing")
    out["empty"] = str(root / "empty")
    os.makedirs(os.path.join(out["empty"], "checkpoints"))
    step = copy("truncated")
    for dirpath, _, files in os.walk(os.path.join(step, "state")):
        for f in files:
            if "/d" in dirpath[len(step):]:
                p = os.path.join(dirpath, f)
                os.truncate(p, os.path.getsize(p) // 2)
    step = copy("no_manifest")
    for dirpath, _, files in os.walk(os.path.join(step, "state")):
        for f in files:
            if f == "manifest.ocdbt":
                os.remove(os.path.join(dirpath, f))
    step = copy("truncated_config")
    cfg_file = os.path.join(step, "config", "metadata")
    os.truncate(cfg_file, os.path.getsize(cfg_file) // 2)
    return out


def bad_inputs(tiny_checkpoint: str, tiny_world: dict, root) -> list[tuple[str, str, list[str], bytes, str]]:
    """The corpus: (input, entry point, argv, stdin bytes, what the error line must name)."""
    root.mkdir(parents=True, exist_ok=True)
    image = _noise_png(root / "scene.png")
    notimage = root / "notes.png"
    notimage.write_text("not an image")
    ck = _damaged_checkpoints(tiny_checkpoint, root / "ckpts")
    data = root / "data"
    shutil.copytree(tiny_world["dir"], data)
    _truncated(os.path.join(tiny_world["dir"], "train.arrayrecord"), data / "train.arrayrecord")
    _truncated(os.path.join(tiny_world["dir"], "test.arrayrecord"), data / "test.arrayrecord")
    pool = _truncated(os.path.join(tiny_world["dir"], "unlabeled.arrayrecord"), root / "pool.arrayrecord", 0.9)
    tiny = "configs/tabletop_tiny.py:smoke"
    chat = lambda ckpt, img=image: ["--checkpoint", ckpt, "--image", str(img), "--out_dir", str(root / "boxes"),  # noqa: E731
                                    "--no_warmup"]  # the errors come before or without any compile
    rows = [
        ("missing checkpoint", "chat", chat(ck["missing"]), b"", ck["missing"]),
        ("empty checkpoint dir", "chat", chat(ck["empty"]), b"", ck["empty"]),
        ("truncated array files", "chat", chat(ck["truncated"]), b"", ck["truncated"]),
        ("checkpoint without manifest", "chat", chat(ck["no_manifest"]), b"", ck["no_manifest"]),
        ("truncated config JSON", "chat", chat(ck["truncated_config"]), b"", ck["truncated_config"]),
        ("missing image", "chat", chat(tiny_checkpoint, root / "none.png"), b"", "none.png"),
        ("image file that is not an image", "chat", chat(tiny_checkpoint, notimage), b"", "notes.png"),
        ("non-UTF-8 stdin", "chat", chat(tiny_checkpoint), b"\xff\xfe give me\n", "stdin line 1"),
        ("missing config file", "train", ["--config", "configs/none.py", "--workdir", str(root / "t1")], b"",
         "configs/none.py"),
        ("unknown config key", "train", ["--config", tiny, "--workdir", str(root / "t2"), "--config.train.nope=1"],
         b"", "train.nope"),
        ("negative checkpoint interval", "train", ["--config", tiny, "--workdir", str(root / "t3"),
                                                   "--config.train.ckpt_every=-1"], b"", "train.ckpt_every"),
        ("missing tokenizer", "train", ["--config", tiny, "--workdir", str(root / "t4"),
                                        f"--config.tokenizer.path={root / 'none.model'}"], b"", "none.model"),
        ("truncated train records", "train", ["--config", tiny, "--workdir", str(root / "t5"),
                                              f"--config.data.dir={data}",
                                              f"--config.tokenizer.path={tiny_world['tokenizer']}"], b"",
         str(data / "train.arrayrecord")),
        ("missing checkpoint", "evaluate", ["--checkpoint", ck["missing"], "--out", str(root / "e.json")], b"",
         ck["missing"]),
        ("truncated config JSON", "evaluate", ["--checkpoint", ck["truncated_config"], "--out", str(root / "e.json")],
         b"", ck["truncated_config"]),
        ("truncated test records", "evaluate", ["--checkpoint", tiny_checkpoint, "--data", str(data), "--out",
                                                str(root / "e.json"), "--evals", "ivg"], b"",
         str(data / "test.arrayrecord")),
        ("missing pool", "selfplay", ["--checkpoint", tiny_checkpoint, "--pool", str(root / "none.arrayrecord"),
                                      "--out", str(root / "sp1"), "--no_progress"], b"", "none.arrayrecord"),
        ("truncated pool", "selfplay", ["--checkpoint", tiny_checkpoint, "--pool", pool, "--out", str(root / "sp2"),
                                        "--no_progress"], b"", pool),
        ("truncated checkpoint", "selfplay", ["--checkpoint", ck["truncated"], "--pool",
                                              os.path.join(tiny_world["dir"], "unlabeled.arrayrecord"), "--out",
                                              str(root / "sp3"), "--no_progress"], b"", ck["truncated"]),
        ("merge of no run", "selfplay", ["--out", str(root / "sp4"), "--merge"], b"", str(root / "sp4")),
    ]
    return rows


def run_entry_point(entry: str, argv: list[str], stdin: bytes, monkeypatch) -> int:
    import importlib

    module = importlib.import_module(f"sinvig_jax.{entry}")
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin), encoding="utf-8"))
    return module.main(argv)


@pytest.fixture(scope="module")
def corpus(tiny_checkpoint, tiny_world, tmp_path_factory):
    return bad_inputs(tiny_checkpoint, tiny_world, tmp_path_factory.mktemp("bad_inputs"))


CORPUS_SIZE = 20


@pytest.mark.parametrize("k", range(CORPUS_SIZE))
def test_bad_input_gives_one_error_line_naming_it(corpus, k, capsys, monkeypatch):
    assert len(corpus) == CORPUS_SIZE
    what, entry, argv, stdin, names = corpus[k]
    try:
        rc = run_entry_point(entry, argv, stdin, monkeypatch)
    except SystemExit as e:  # config_lib's own exit for a bad --config (it prints the same style)
        rc = e.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert rc == cli.EXIT_USAGE, f"{what} ({entry}): rc {rc}\n{err[-2000:]}"
    assert "Traceback" not in err and len(lines) == 1, f"{what} ({entry}):\n{err[-2000:]}"
    assert names in lines[0], f"{what} ({entry}): {lines[0]!r} does not name {names!r}"


def test_debug_flag_shows_the_traceback(tiny_checkpoint, tmp_path, monkeypatch):
    argv = ["--checkpoint", str(tmp_path / "missing"), "--image", _noise_png(tmp_path / "i.png"), "--debug"]
    with pytest.raises(ckpt_lib.CheckpointNotFoundError):
        run_entry_point("chat", argv, b"", monkeypatch)
