"""Shared fixtures. 8 fake CPU devices so sharding tests run anywhere (must be set before jax loads)."""

import os


def _xla_flags(flags: str) -> str:
    """The test flags added to any the caller set: 8 fake CPU devices, and XLA's backend (LLVM)
    optimisation off. The tests' programs are tiny, so compiling is most of their time: level 0 compiles a
    train step ~4x faster (12 s -> 3 s for the tiny model) and runs it slower by milliseconds."""
    for flag in ("--xla_force_host_platform_device_count=8", "--xla_backend_optimization_level=0"):
        if flag.split("=")[0] not in flags:
            flags = f"{flags} {flag}".strip()
    return flags


os.environ["XLA_FLAGS"] = _xla_flags(os.environ.get("XLA_FLAGS", ""))
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import contextlib  # noqa: E402
import random  # noqa: E402

import pytest  # noqa: E402

_WORDS = ("give me the red blue green yellow cup mug ball box bowl bottle plate which one is it yes no "
          "left right top bottom near between second from please thanks big small that this one on table "
          "do you mean a an of and i want pass hand over sorry don't understand what colour").split()


def corpus(n: int = 3000, seed: int = 0) -> list[str]:
    rng = random.Random(seed)
    return [" ".join(rng.choice(_WORDS) for _ in range(rng.randint(2, 10))) for _ in range(n)]


@pytest.fixture(scope="session")
def tokenizer(tmp_path_factory):
    from sinvig_jax.tokenizer import Tokenizer

    path = tmp_path_factory.mktemp("tok") / "tok.model"
    return Tokenizer.train(corpus(), path, vocab_size=1200)


@contextlib.contextmanager
def persistent_compile_cache(directory: str):
    """JAX's persistent compilation cache in `directory` for the block, every program stored (no minimum
    compile time or size), the process's settings restored after. Each `jax.jit` of a new function
    compiles its own programs; with the cache an identical program is loaded instead."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    before = {k: getattr(jax.config, k) for k in keys}
    for k, v in zip(keys, (directory, 0, 0), strict=True):
        jax.config.update(k, v)
    compilation_cache.reset_cache()
    try:
        yield
    finally:
        for k, v in before.items():
            jax.config.update(k, v)
        compilation_cache.reset_cache()


def tiny_model_config(**overrides):
    """A model small enough to compile in seconds; widths divisible by 8 for FSDP tests."""
    from sinvig_jax.models import get_model_config

    m = get_model_config("tabletop_tiny")
    m.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_width=8, resnet_stages=2,
             image_size=16, max_enc_text_len=64, max_dec_len=24, vocab_size=1104, dropout=0.0, drop_path=0.0,
             dtype="float32")
    m.update(overrides)
    return m


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A small tabletop world (all splits) and its tokenizer: {'dir': ..., 'tokenizer': path}."""
    from data_pipelines.tabletop import WorldConfig, write_dataset
    from sinvig_jax.tokenizer import Tokenizer

    d = tmp_path_factory.mktemp("tiny_world")
    write_dataset(d, WorldConfig.small(), progress=False)
    with open(d / "corpus.txt") as f:
        Tokenizer.train(f.readlines(), d / "tokenizer.model", vocab_size=1104)
    return {"dir": str(d), "tokenizer": str(d / "tokenizer.model")}


def tiny_train_config(world: dict, **train_overrides):
    """configs/tabletop_tiny.py shape of config, with the tiny model, on `tiny_world`."""
    from sinvig_jax import config_lib

    c = config_lib.load_config("configs/tabletop_tiny.py:smoke")
    c.unlock()
    c.model = tiny_model_config()
    c.tokenizer.path = world["tokenizer"]
    c.data.dir = world["dir"]
    c.data.batch_size = 8
    c.train.update(train_overrides)
    return c


# -- a tiny model for inference tests (agent, self-play, evaluation) --------------------------------


def tiny_inference_config(tokenizer_path: str, vocab_size: int):
    """A full config whose model is a few-thousand-parameter encoder-decoder (16 px images, 96 encoder
    tokens, 10 decoder positions); decode settings small enough for fast tests."""
    from configs import common
    from sinvig_jax.models import get_model_config

    c = common.base_config()
    m = get_model_config("tabletop_tiny")
    m.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_width=8, resnet_stages=2,
             image_size=16, max_enc_text_len=96, max_dec_len=10, vocab_size=-(-vocab_size // 64) * 64,
             dropout=0.0, drop_path=0.0, dtype="float32")
    c.model = m
    c.tokenizer.path = str(tokenizer_path)
    c.tokenizer.vocab_size = vocab_size
    c.decode.update(beam_size=1, max_question_len=6, stop_threshold=0.5, max_turns=2)
    return c


@pytest.fixture(scope="session")
def tiny_inference_init(tokenizer):
    """(config, init(seed) -> variables) of the tiny inference model (init compiled once), using the
    session tokenizer."""
    import jax

    from sinvig_jax.models import build_model, init_variables

    config = tiny_inference_config(tokenizer.path, tokenizer.vocab_size)
    init = jax.jit(lambda r: init_variables(build_model(config.model), r))
    return config, lambda seed: init(jax.random.key(seed))


@pytest.fixture(scope="session")
def tiny_inference(tiny_inference_init):
    """(config, variables) of the tiny inference model, seed 0."""
    config, init = tiny_inference_init
    return config, init(0)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_inference):
    """A workdir holding the tiny model as a step-1 checkpoint (the layout `train` writes), whose config
    points at the session tokenizer: what `Agent.load` / `load_for_inference` read."""
    import numpy as np

    from sinvig_jax.checkpoint import Checkpointer

    config, variables = tiny_inference
    workdir = str(tmp_path_factory.mktemp("tiny_ckpt"))
    ckpt = Checkpointer(workdir, keep=1)
    state = {"step": np.int32(1), "params": variables["params"], "batch_stats": {}, "nonfinite": np.int32(0)}
    ckpt.save(1, state, {"note": "tiny test checkpoint"}, config)
    ckpt.close()
    return workdir
