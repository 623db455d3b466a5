"""Tokenizer (ids, boxes), prompt formats and truncation, and the config loader."""

import subprocess
import sys

import numpy as np
import pytest

from sinvig_jax import config_lib, prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.prompts import Task


# -- boxes ---------------------------------------------------------------------------------------
def test_box_round_trip_within_one_bin():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        w, h = rng.integers(8, 4000, size=2).astype(float)
        x0, x1 = np.sort(rng.uniform(0, w, 2))
        y0, y1 = np.sort(rng.uniform(0, h, 2))
        if x1 - x0 < 1e-3 or y1 - y0 < 1e-3:
            continue
        box = np.array([x0, y0, x1, y1])
        bins = tk.box_to_bins(box, w, h)
        assert bins.dtype == np.int32 and bins.min() >= 0 and bins.max() <= 999
        back = tk.bins_to_box(bins, w, h)
        err_bins = np.abs(back - box) / (np.array([w, h, w, h]) / 999)
        assert err_bins.max() <= 1.0 + 1e-6, (box, back, err_bins)
        # bins of the decoded box are the same bins: the inverse is exact
        if back[2] > back[0] and back[3] > back[1]:  # boxes thinner than a bin decode degenerate
            np.testing.assert_array_equal(tk.box_to_bins(back, w, h), bins)


def test_box_encoding_matches_reference_formula():
    # 640x480 image, box (64, 48, 320, 240): normalised 0.1, 0.1, 0.5, 0.5 -> round(v*999)
    np.testing.assert_array_equal(tk.box_to_bins([64, 48, 320, 240], 640, 480), [100, 100, 500, 500])
    # clipped to [0.001, 0.999]
    np.testing.assert_array_equal(tk.box_to_bins([0, 0, 640, 480], 640, 480), [1, 1, 998, 998])
    assert tk.box_to_token_ids([64, 48, 320, 240], 640, 480) == [104, 104, 504, 504]


@pytest.mark.parametrize("box,msg", [
    ([10, 10, 5, 20], "degenerate"),
    ([10, 10, 20, 10], "degenerate"),
    ([0, 0, np.nan, 5], "non-finite"),
    ([0, 0, np.inf, 5], "non-finite"),
    ([-20, 0, 10, 10], "outside"),
    ([0, 0, 10, 130], "outside"),
    ([0, 0, 10], "4 coordinates"),
])
def test_bad_boxes_rejected(box, msg):
    with pytest.raises(tk.BoxError, match=msg):
        tk.box_to_bins(box, 100, 120)


def test_boxes_to_bins_equals_box_to_bins_row_by_row_and_names_the_first_bad_row():
    rng = np.random.default_rng(1)
    w, h = 96.0, 72.0
    lo = rng.uniform(-1.0, 50.0, (300, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0.01, 60.0, (300, 2))], -1).clip(max=[w + 1, h + 1, w + 1, h + 1])
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
    want = np.stack([tk.box_to_bins(b, w, h) for b in boxes])
    got = tk.boxes_to_bins(boxes, w, h)
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, want)
    assert tk.boxes_to_bins(np.zeros((0, 4)), w, h).shape == (0, 4)
    for bad, msg in [([0, 0, np.nan, 5], "non-finite"), ([10, 10, 5, 20], "degenerate"), ([0, 0, 10, 80], "outside")]:
        with pytest.raises(tk.BoxError, match=msg):
            tk.boxes_to_bins([[1, 1, 5, 5], bad, [10, 10, 5, 20]], w, h)
    with pytest.raises(tk.BoxError, match="image size"):
        tk.boxes_to_bins([[1, 1, 5, 5]], 0, h)


def test_box_within_tolerance_is_clipped():
    np.testing.assert_array_equal(tk.box_to_bins([-0.5, 0, 100.5, 120], 100, 120), [1, 1, 998, 998])


def test_bins_out_of_range_rejected():
    with pytest.raises(tk.BoxError):
        tk.bins_to_box([0, 0, 1000, 5], 10, 10)
    with pytest.raises(tk.BoxError):
        tk.token_ids_to_box([3, 4, 5, 6], 10, 10)  # 3 is <unk>, not a bin


# -- tokenizer -----------------------------------------------------------------------------------
def test_fixed_ids(tokenizer):
    sp = tokenizer.sp
    assert [sp.id_to_piece(i) for i in range(4)] == ["<pad>", "<s>", "</s>", "<unk>"]
    assert all(sp.id_to_piece(tk.BIN_OFFSET + i) == f"<bin_{i}>" for i in range(1000))
    assert tokenizer.vocab_size > tk.FIRST_TEXT_ID
    assert tokenizer.encode("<bin_17>")[-1] == tk.BIN_OFFSET + 17
    assert tokenizer.yes_id != tokenizer.no_id


def test_ids_stable_across_save_load(tokenizer, tmp_path):
    loaded = tk.Tokenizer.load(tokenizer.path)
    text = "give me the red cup <bin_3><bin_999><bin_0><bin_500> please"
    assert loaded.encode(text) == tokenizer.encode(text)
    assert loaded.decode(loaded.encode(text)) == text
    assert [loaded.sp.piece_to_id(f"<bin_{i}>") for i in range(1000)] == list(range(4, 1004))
    # a second training on a different corpus keeps the bin ids
    other = tk.Tokenizer.train(["completely different words here"] * 50 + ["yes", "no"] * 20,
                               tmp_path / "o.model", vocab_size=1100)
    assert other.encode("<bin_42>")[-1] == loaded.encode("<bin_42>")[-1] == 46


def test_decode_stops_at_eos(tokenizer):
    ids = [tk.BOS_ID] + tokenizer.encode("the red cup") + [tk.EOS_ID] + tokenizer.encode("junk")
    assert tokenizer.decode(ids) == "the red cup"


def test_missing_tokenizer_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        tk.Tokenizer.load(tmp_path / "nope.model")


# -- prompts -------------------------------------------------------------------------------------
TURNS = [("which colour is it?", "red"), ("is it on the left?", "no, on the right")]


def test_prompt_text_per_task():
    q = prompts.build_prompt(Task.QUESTIONER, request="give me the cup", turns=TURNS[:1])
    assert q.text() == ('#instruction: be helpful, and ask for clarification if unsure.\n'
                        '#context: "human: give me the cup agent: which colour is it? human: red"')
    g = prompts.build_prompt(Task.GUESSER, request="give me the cup", turns=TURNS)
    assert g.text().startswith("#instruction: be helpful, and output bounding box only.\n#context: ")
    assert g.text().endswith('human: no, on the right"')
    o = prompts.build_prompt(Task.ORACLE_ANSWER, request="give me the cup", turns=TURNS[:1],
                             question="is it on the left?", region_bins=[1, 2, 3, 4])
    assert o.text().endswith('agent: is it on the left?"\n#region: <bin_1><bin_2><bin_3><bin_4>')
    assert o.text().startswith("#instruction: be helpful, and answer questions.")
    r = prompts.build_prompt(Task.ORACLE_REQUEST, region_bins=[5, 6, 7, 8])
    assert r.text() == ('#instruction: be helpful, and answer questions.\n#context: ""\n'
                        "#region: <bin_5><bin_6><bin_7><bin_8>")
    c = prompts.build_prompt(Task.CAPTION)
    assert c.text() == "#instruction: what do you see?"
    s = prompts.build_prompt(Task.STOP, request="give me the cup", turns=TURNS)
    assert s.text().startswith("#instruction: is it clear?")
    assert prompts.stop_target(2, 2) == "yes" and prompts.stop_target(1, 2) == "no"


@pytest.mark.parametrize("kwargs,msg", [
    (dict(task=Task.QUESTIONER, request="  "), "empty initial request"),
    (dict(task=Task.GUESSER, request="cup", turns=[("q", "")]), "empty answer"),
    (dict(task=Task.ORACLE_ANSWER, request="cup", region_bins=[1, 2, 3, 4]), "needs the agent's question"),
    (dict(task=Task.ORACLE_REQUEST), "needs the target region"),
    (dict(task=Task.GUESSER, request="cup", region_bins=[1, 2, 3, 4]), "takes no region"),
    (dict(task=Task.ORACLE_REQUEST, region_bins=[1, 2, 3, 1000]), "4 bins"),
])
def test_prompt_errors(kwargs, msg):
    with pytest.raises(prompts.PromptError, match=msg):
        prompts.build_prompt(**kwargs)


def test_encode_prompt_and_target(tokenizer):
    p = prompts.build_prompt(Task.ORACLE_ANSWER, request="give me the cup", turns=TURNS[:1],
                             question="is it on the left?", region_bins=[1, 2, 3, 4])
    ids = prompts.encode_prompt(tokenizer, p, max_len=200)
    assert ids[0] == tk.BOS_ID and ids[-1] == tk.EOS_ID and ids.dtype == np.int32
    np.testing.assert_array_equal(ids[-5:-1], [5, 6, 7, 8])  # region bins right before EOS
    t = prompts.encode_target(tokenizer, Task.GUESSER, [10, 20, 30, 40], max_len=8)
    np.testing.assert_array_equal(t, [tk.BOS_ID, 14, 24, 34, 44, tk.EOS_ID])
    t = prompts.encode_target(tokenizer, Task.QUESTIONER, "which one " * 50, max_len=10)
    assert len(t) == 10 and t[0] == tk.BOS_ID and t[-1] == tk.EOS_ID


def test_truncation_drops_oldest_turns_keeps_header_and_region(tokenizer):
    turns = [(f"is it the {c} one?", "no") for c in ["red", "blue", "green", "yellow"] * 5] + [("left?", "yes")]
    p = prompts.build_prompt(Task.ORACLE_ANSWER, request="give me the cup", turns=turns,
                             question="is it big?", region_bins=[9, 8, 7, 6])
    full = prompts.encode_prompt(tokenizer, p, max_len=10_000)
    head = [tk.BOS_ID] + tokenizer.encode(p.header) + tokenizer.encode('\n#context: "')
    fixed = len(head) + 4 + len(tokenizer.encode('"')) + len(tokenizer.encode("\n#region: ")) + 1
    newest = len(tokenizer.encode("agent: is it big?"))
    request = len(tokenizer.encode("human: give me the cup"))
    for extra in (0, 8, 20, 35):
        max_len = fixed + newest + request + extra
        ids = prompts.encode_prompt(tokenizer, p, max_len=max_len)
        assert len(ids) <= max_len < len(full)
        assert ids[: len(head)].tolist() == head  # header intact
        np.testing.assert_array_equal(ids[-5:], [13, 12, 11, 10, tk.EOS_ID])  # region intact
        text = " ".join(tokenizer.decode(ids[1:]).split())
        assert text.endswith('agent: is it big? " #region: <bin_9><bin_8><bin_7><bin_6>'), text
        assert "human: give me the cup" in text  # the request outlives the oldest turns
        assert "red" not in text  # the oldest turns (red, ...) went first
        if extra >= 20:
            assert "left? human: yes" in text  # the newest full turn is kept when it fits
    ids = prompts.encode_prompt(tokenizer, p, max_len=fixed + newest)
    assert "give me the cup" not in tokenizer.decode(ids) and "is it big?" in tokenizer.decode(ids)
    assert tokenizer.decode(ids).startswith("#instruction: be helpful, and answer questions. \n#context:")
    with pytest.raises(prompts.PromptError, match="cannot hold"):
        prompts.encode_prompt(tokenizer, p, max_len=fixed - 1)


# -- config loader -------------------------------------------------------------------------------
CONFIG = '''
import ml_collections
def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.lr = 1e-3
    c.steps = 10
    c.flag = False
    c.name = "x"
    c.sizes = (1, 2)
    c.opt = None
    c.data = ml_collections.ConfigDict({"mixture": {"a": 1.0, "b": 0.1}})
    c.arg = arg or ""
    return c
'''


@pytest.fixture
def config_file(tmp_path):
    p = tmp_path / "cfg.py"
    p.write_text(CONFIG)
    return str(p)


def test_config_overrides_typed(config_file):
    c = config_lib.load_config(config_file + ":small", [
        "--config.lr=3e-5", "--config.steps=7", "--config.flag=true", "--config.name=y",
        "--config.sizes=(3,4,5)", "--config.data.mixture.b=0", "--config.opt=adamw"])
    assert c.arg == "small"
    assert c.lr == 3e-5 and isinstance(c.lr, float)
    assert c.steps == 7 and isinstance(c.steps, int)
    assert c.flag is True and c.name == "y" and c.sizes == (3, 4, 5) and c.opt == "adamw"
    assert c.data.mixture.b == 0.0 and isinstance(c.data.mixture.b, float)


@pytest.mark.parametrize("override,msg", [
    ("--config.lrr=1", "unknown config key 'lrr'"),
    ("--config.data.mixtur.a=1", "unknown config key 'data.mixtur'"),
    ("--config.data.mixture.c=1", "unknown config key 'data.mixture.c'"),
    ("--config.steps=1.5", "cannot parse"),
    ("--config.flag=maybe", "cannot parse"),
    ("--config.steps", "must look like"),
])
def test_config_bad_overrides(config_file, override, msg):
    with pytest.raises(config_lib.ConfigError, match=msg):
        config_lib.load_config(config_file, [override])


def test_config_missing_file():
    with pytest.raises(config_lib.ConfigError, match="does not exist"):
        config_lib.load_config("configs/nope.py")


def test_split_config_args():
    rest, ov = config_lib.split_config_args(["--workdir", "w", "--config.a=1", "--config.b", "2"])
    assert rest == ["--workdir", "w"] and ov == ["--config.a=1", "--config.b=2"]


def test_entry_point_rejects_unknown_key():
    r = subprocess.run([sys.executable, "-m", "sinvig_jax.train", "--config", "configs/tabletop_tiny.py",
                        "--workdir", "/nonexistent-unused", "--config.no_such_key=1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "unknown config key 'no_such_key'" in r.stderr


def test_real_configs_load():
    for spec in ("configs/tabletop_tiny.py", "configs/tabletop_tiny.py:smoke", "configs/sinvig_huge.py"):
        c = config_lib.load_config(spec)
        assert c.model.vocab_size >= c.tokenizer.vocab_size


def test_cli_logging_shows_project_info_lines_after_orbax_took_the_root_logger(capsys):
    import logging

    import orbax.checkpoint  # noqa: F401  (gives the root logger a WARNING handler first)

    import sinvig_jax

    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    try:
        # as a command line sees it: a library's basicConfig() left a plain stderr handler at WARNING
        root.handlers[:] = [logging.StreamHandler()]
        root.setLevel(logging.WARNING)
        sinvig_jax.setup_cli_logging()
        logging.getLogger("sinvig_jax.train").info("mesh of 8 devices")
        logging.getLogger("some_library").info("chatter")
        err = capsys.readouterr().err
        assert "sinvig_jax.train INFO mesh of 8 devices" in err and "chatter" not in err
    finally:
        root.handlers[:], root.level = saved
        logging.getLogger("sinvig_jax").setLevel(logging.NOTSET)
