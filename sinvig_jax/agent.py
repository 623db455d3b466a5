"""The interactive agent: one checkpoint (+ config + tokenizer) playing every role.

    agent = Agent.load("workdirs/tabletop_r0")
    reply = agent.step(image, "give me the cup", turns=[])      # AgentReply(kind='question', text=...)
    reply = agent.step(image, "give me the cup", [(reply.text, "the red one")])   # ... or kind='box'
    reply = agent.correct(image, request, turns, reply.box, "no, the one on the left")

Roles (prompts from `sinvig_jax.prompts`, model calls from `sinvig_jax.inference.RoleModel`):
`stop` (p_yes of "is it clear?"), `ask` (Questioner), `ground` (Guesser: a box in PIXEL coordinates of
the original image), `answer` / `request` (Oracle, given the target box) and `caption`. Every role has a
batched form (`*_batch`, lists in, lists/arrays out) that the self-play engine uses; the single-query
methods are thin wrappers over them.

Image features: the ResNet half of the encoder depends on the image only, not on the prompt, so a
caller that asks several roles about the same images computes `feats = agent.image_features(images)`
once and passes `features=feats` (or `feats.take(rows)`, rows aligned with the queries) to every
batched role; without it each call computes them itself. `step` does this for its two calls.

Design choices:
- Step: the stop predictor is consulted before every turn (TiO); the agent grounds when
  p_yes >= decode.stop_threshold or when `max_turns` questions were asked, else asks.
- Online correction: text the user adds after a final box becomes a NEW turn
  (agent: CORRECTION_QUESTION, human: user_text), so the Guesser sees it the way it sees any answer
  to a yes/no question ("is it this one?" / "no, the one on the left"); the previous box itself is
  validated but not shown to the model (its prompts have no place for it).
- Bucketing: a batch is split into chunks of at most `max_batch` rows, each padded (by repeating
  its first row) to the next power of two, and each chunk's encoder text is padded to the smallest
  of `length_buckets(max_enc_text_len)` (16, 24, 32, 48, 64, 96, ...: powers of two and 1.5x powers
  of two, at most a third padding) that holds its longest prompt, so jit compiles a bounded set of
  shapes while short prompts do not pay for max_enc_text_len. Pads are masked out of every attention,
  so the padded length changes no output (up to float32 summation order).
- An empty generated utterance is recorded as EMPTY_UTTERANCE so a dialogue always stays a valid prompt.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from sinvig_jax import prompts
from sinvig_jax import tokenizer as tk
from sinvig_jax.inference import ImageFeatures, RoleModel, box_tokens_to_pixels
from sinvig_jax.prompts import Task, bucket  # noqa: F401 (bucket: part of this API)

log = logging.getLogger(__name__)

MIN_IMAGE_SIDE = 8  # pixels; smaller images carry no usable detail and are almost surely a mistake
MAX_HISTORY_TURNS = 32  # longer histories are rejected; within it, prompts truncate the oldest turns
CORRECTION_QUESTION = "is it this one?"
EMPTY_UTTERANCE = "..."
DEFAULT_DECODE = {"beam_size": 1, "max_question_len": 24, "stop_threshold": 0.5, "max_turns": 5}

Turns = Sequence[tuple[str, str]]


class AgentInputError(ValueError):
    """An input the agent cannot use (image type/size, empty text, overlong history, ...)."""


# --------------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(eq=False)
class PreparedImage:
    """A validated RGB image plus its model inputs per image size (computed once, then cached)."""

    image: Image.Image
    _pixels: dict[int, np.ndarray] = dataclasses.field(default_factory=dict, repr=False)

    @property
    def width(self) -> int:
        return self.image.size[0]

    @property
    def height(self) -> int:
        return self.image.size[1]

    @property
    def size(self) -> np.ndarray:
        return np.asarray([self.width, self.height], np.int32)

    def pixels(self, size: int) -> np.ndarray:
        """float32 [size, size, 3] in [-1, 1], warped to a square (as in training)."""
        if size not in self._pixels:
            from sinvig_jax.images import preprocess_image

            self._pixels[size] = preprocess_image(self.image, size)
        return self._pixels[size]


ImageLike = PreparedImage | Image.Image | np.ndarray | bytes | str | os.PathLike


def prepare_image(image: ImageLike) -> PreparedImage:
    """Validates an image given as a PIL image, HxW[xC] array (uint8, or float in [0, 1]), PNG/JPEG bytes
    or a file path, and returns it as a PreparedImage. Raises AgentInputError saying what is wrong."""
    if isinstance(image, PreparedImage):
        return image
    if isinstance(image, (str, os.PathLike)):
        path = os.fspath(image)
        if not os.path.isfile(path):
            raise AgentInputError(f"image file {path!r} does not exist")
        with open(path, "rb") as f:
            image = f.read()
    if isinstance(image, (bytes, bytearray, memoryview)):
        if not len(image):
            raise AgentInputError("image bytes are empty")
        try:
            img = Image.open(io.BytesIO(bytes(image)))
            img.load()
        except Exception as e:  # PIL raises many types for garbage bytes
            raise AgentInputError(f"image bytes do not decode as an image ({e})") from e
    elif isinstance(image, np.ndarray):
        img = _array_to_image(image)
    elif isinstance(image, Image.Image):
        img = image
    else:
        raise AgentInputError(f"unsupported image type {type(image).__name__}: pass a PIL image, a numpy array, "
                              "PNG/JPEG bytes or a file path")
    w, h = img.size
    if w < MIN_IMAGE_SIDE or h < MIN_IMAGE_SIDE:
        raise AgentInputError(f"image is {w}x{h} px; the agent needs at least {MIN_IMAGE_SIDE} px per side")
    return PreparedImage(img.convert("RGB") if img.mode != "RGB" else img.copy())


def _array_to_image(a: np.ndarray) -> Image.Image:
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[-1] in (3, 4))):
        raise AgentInputError(f"image array must be HxW, HxWx3 or HxWx4, got shape {a.shape}")
    if a.size == 0:
        raise AgentInputError(f"image array is empty (shape {a.shape})")
    if a.dtype == np.uint8:
        return Image.fromarray(a)
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0:
            raise AgentInputError("float image arrays must hold finite values in [0, 1] (or pass uint8)")
        return Image.fromarray(np.round(a * 255.0).astype(np.uint8))
    raise AgentInputError(f"image array dtype must be uint8 or float, got {a.dtype}")


# --------------------------------------------------------------------------------------------------
# Replies, validation, bucketing
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AgentReply:
    """One agent turn: a clarifying question or the final box (pixel xyxy of the original image)."""

    kind: str  # 'question' | 'box'
    text: str | None
    box: np.ndarray | None
    p_yes: float | None  # the stop predictor's p("yes, it is clear"); None where it was not asked
    latency_s: float
    turns: tuple[tuple[str, str], ...]  # the dialogue the reply was computed from


def _text(s: Any, what: str) -> str:
    if not isinstance(s, str):
        raise AgentInputError(f"{what} must be a string, got {type(s).__name__}")
    t = " ".join(s.split())
    if not t:
        raise AgentInputError(f"empty {what}")
    return t


def _turns(turns: Turns | None) -> tuple[tuple[str, str], ...]:
    turns = tuple(turns or ())
    if len(turns) > MAX_HISTORY_TURNS:
        raise AgentInputError(f"dialogue has {len(turns)} turns; at most {MAX_HISTORY_TURNS} are accepted "
                              "(the prompt keeps the newest ones that fit)")
    out = []
    for k, t in enumerate(turns):
        if not isinstance(t, (tuple, list)) or len(t) != 2:
            raise AgentInputError(f"turn {k} must be a (question, answer) pair, got {t!r}")
        out.append((_text(t[0], f"question of turn {k}"), _text(t[1], f"answer of turn {k}")))
    return tuple(out)


def _check_inside(box, width: int, height: int, tolerance: float = 1.0) -> None:
    """BoxError unless `box` is 4 finite pixel coordinates inside the image (a model's box may be
    degenerate, x0 == x1, so that is allowed here, unlike for location-token inputs)."""
    b = np.asarray(box, np.float64)
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise tk.BoxError(f"box must be 4 finite coordinates x0 y0 x1 y1, got {np.asarray(box).tolist()}")
    lo, hi = -tolerance, np.array([width, height, width, height]) + tolerance
    if np.any(b < lo) or np.any(b > hi):
        raise tk.BoxError(f"box {b.tolist()} lies outside the {width}x{height} image")


def correction_turns(turns: Turns, user_text: str) -> tuple[tuple[str, str], ...]:
    """The history after the user corrects a final box: one more (CORRECTION_QUESTION, user_text) turn."""
    return (*_turns(turns), (CORRECTION_QUESTION, _text(user_text, "correction text")))


def power_of_two_buckets(max_size: int, min_size: int = 1) -> tuple[int, ...]:
    """(min_size, 2*min_size, ..., max_size): powers of two below max_size, then max_size itself."""
    sizes, s = [], max(1, min_size)
    while s < max_size:
        sizes.append(s)
        s *= 2
    return (*sizes, max_size)


def cheapest_cover(n: int, costs: Mapping[int, float]) -> tuple[int, ...]:
    """The batch buckets, largest first, whose calls cover n rows (each call padded to its bucket) at
    the least total cost, by `costs` {bucket: seconds of one call}. With costs that grow with the
    rows, 18 rows run as 16 + 2 instead of one call padded to 32; where a large bucket costs more
    than two halves (cache effects), it is split too. Ties go to fewer calls, then to fewer padded rows."""
    if n < 0 or not costs:
        raise ValueError(f"cheapest_cover needs n >= 0 and costs, got n {n}, costs {dict(costs)}")
    sizes = sorted(costs, reverse=True)
    best = [(0.0, 0, 0)] * (n + 1)  # (cost, calls, padded rows) of the best cover of m rows
    choice = [0] * (n + 1)
    for m in range(1, n + 1):
        best[m] = (math.inf, 0, 0)
        for b in sizes:
            cost, calls, rows = best[max(0, m - b)]
            key = (cost + costs[b], calls + 1, rows + b)
            if key < best[m]:
                best[m], choice[m] = key, b
    out, m = [], n
    while m > 0:
        out.append(choice[m])
        m = max(0, m - choice[m])
    return tuple(sorted(out, reverse=True))


def length_buckets(max_size: int, min_size: int = 16) -> tuple[int, ...]:
    """(min_size, 1.5*min_size, 2*min_size, 3*min_size, 4*min_size, ...) below max_size, then max_size:
    a padded length is at most 1.5x the needed one (plus min_size), with ~2 sizes per doubling."""
    sizes, s = [], max(1, min_size)
    while s < max_size:
        sizes.append(s)
        if s * 3 // 2 < max_size and s % 2 == 0:
            sizes.append(s * 3 // 2)
        s *= 2
    return (*sizes, max_size)


def _same_length(**lists: Sequence) -> int:
    lens = {k: len(v) for k, v in lists.items()}
    if len(set(lens.values())) > 1:
        raise AgentInputError(f"batched inputs differ in length: {lens}")
    return next(iter(lens.values()))


COMPILE_CACHE = os.path.join("~", ".cache", "sinvig_jax", "jax_compile")


def use_compile_cache(path: str | None = None) -> str:
    """JAX's persistent compilation cache in `path` (default COMPILE_CACHE), unless the process already
    has one (`compile_cache.enable_compile_cache`): a warm-up compiles once per machine, later loads read the
    programs. Returns the directory in use."""
    from sinvig_jax.compile_cache import enable_compile_cache

    return enable_compile_cache(path or os.environ.get("SINVIG_COMPILE_CACHE") or COMPILE_CACHE)


_ROLE_MODELS: dict[str, RoleModel] = {}


def shared_role_model(model_config, tokenizer: tk.Tokenizer) -> RoleModel:
    """One RoleModel (hence one set of compiled functions) per model architecture and yes/no ids, so
    agents loaded from several checkpoints of the same model share their jit caches."""
    from sinvig_jax.models import build_model

    key = json.dumps({"model": model_config.to_dict() if hasattr(model_config, "to_dict") else dict(model_config),
                      "yes": tokenizer.yes_id, "no": tokenizer.no_id, "vocab": tokenizer.vocab_size},
                     sort_keys=True, default=str)
    if key not in _ROLE_MODELS:
        _ROLE_MODELS[key] = RoleModel(build_model(model_config), yes_id=tokenizer.yes_id, no_id=tokenizer.no_id,
                                      text_vocab_size=tokenizer.vocab_size)
    return _ROLE_MODELS[key]


# --------------------------------------------------------------------------------------------------
# The agent
def local_devices(devices: Sequence[Any] | int | str | None = None) -> list:
    """The devices an Agent's calls run on: None or 1 the default device, 'all' every device of this
    process (a host's accelerators), N the first N of them, or a list of jax devices."""
    if devices is None:
        return [jax.devices()[0]]
    if isinstance(devices, str):
        if devices == "all":
            return list(jax.local_devices())
        if not devices.isdigit():
            raise ValueError(f"devices {devices!r}: expected 'all', a count or a list of devices")
        devices = int(devices)
    if isinstance(devices, int):
        have = jax.local_devices()
        if not 1 <= devices <= len(have):
            raise ValueError(f"devices {devices}: this process has {len(have)} local devices")
        return list(have[:devices])
    out = list(devices)
    if not out:
        raise ValueError("devices: an empty list")
    return out


# --------------------------------------------------------------------------------------------------
class Agent:
    """Every role of one model, batched. Construct with `Agent.load(checkpoint_dir)` or directly from
    (config, variables, tokenizer); decoding options default to `config.decode` and can be overridden.
    Text roles never emit ids beyond the tokenizer (a model's vocab may be padded past it).
    `devices` (`local_devices`: a count, 'all' or a list): more than one puts the weights on each and
    splits every call's rows over them (data parallel), as self-play on a host's accelerators does."""

    def __init__(self, config, variables: Any, tokenizer: tk.Tokenizer, *, beam_size: int | None = None,
                 stop_threshold: float | None = None, max_turns: int | None = None,
                 max_text_len: int | None = None, max_batch: int = 64, enc_buckets: Sequence[int] | None = None,
                 batch_buckets: Sequence[int] | None = None, name: str = "",
                 devices: Sequence[Any] | int | str | None = None):
        if tokenizer.vocab_size > config.model.vocab_size:
            raise AgentInputError(f"tokenizer has {tokenizer.vocab_size} ids but the model only "
                                  f"{config.model.vocab_size}: wrong tokenizer for this checkpoint?")
        self.config = config
        self.tokenizer = tokenizer
        self.name = name
        self.devices = local_devices(devices)
        self._rows = self._replicated = None
        if len(self.devices) > 1:  # data parallel: weights on every device, each call's rows split over them
            mesh = jax.sharding.Mesh(np.asarray(self.devices), ("data",))
            self._rows = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
            self._replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
            self.variables = jax.device_put(variables, self._replicated)
        else:
            self.variables = jax.tree.map(jnp.asarray, variables)  # on the device once, not per call
        self.role = shared_role_model(config.model, tokenizer)
        decode = dict(DEFAULT_DECODE, **(config.get("decode") or {}))
        self.beam_size = int(beam_size if beam_size is not None else decode["beam_size"])
        self.stop_threshold = float(stop_threshold if stop_threshold is not None else decode["stop_threshold"])
        self.max_turns = int(max_turns if max_turns is not None else decode["max_turns"])
        # The decoder cache holds BOS + max_len outputs, within the position table.
        want = int(max_text_len if max_text_len is not None else decode["max_question_len"])
        self.max_text_len = max(1, min(want, int(config.model.max_dec_len) - 1))
        self.image_size = int(config.model.image_size)
        self.max_enc_len = int(config.model.max_enc_text_len)
        self.max_batch = int(max_batch)
        self.batch_buckets = tuple(sorted(batch_buckets)) if batch_buckets else power_of_two_buckets(self.max_batch)
        if self.batch_buckets[-1] != self.max_batch:
            raise ValueError(f"batch_buckets {self.batch_buckets} must end at max_batch {self.max_batch}")
        if self.max_batch % len(self.devices):
            raise ValueError(f"max_batch {self.max_batch} must be a multiple of the {len(self.devices)} devices "
                             "that share each call's rows")
        self.enc_buckets = tuple(sorted(enc_buckets)) if enc_buckets else length_buckets(self.max_enc_len)
        if self.enc_buckets[-1] != self.max_enc_len:
            raise ValueError(f"enc_buckets {self.enc_buckets} must end at max_enc_text_len {self.max_enc_len}")

    def place(self, rows: Any) -> jax.Array:
        """A call's input (leading axis = rows) on this agent's devices: split over them when they divide
        its rows, else whole on each (a call smaller than the device count); one device: as given."""
        if self._rows is None:
            return jnp.asarray(rows)
        sharding = self._rows if rows.shape[0] % len(self.devices) == 0 else self._replicated
        return jax.device_put(rows, sharding)

    def _placed(self, features: ImageFeatures) -> ImageFeatures:
        return features if self._rows is None else ImageFeatures(self.place(features.feats))

    @classmethod
    def load(cls, checkpoint_dir: str, *, tokenizer_path: str | None = None, which: str = "latest",
             weights: str = "auto", warmup: bool | str = False, compile_cache: str | None = None,
             **options) -> Agent:
        """Loads checkpoint, config and tokenizer once, by the rules every loader shares (`loading.load`:
        the tokenizer is `config.tokenizer.path` unless `tokenizer_path` is given; a relative path is
        tried from the cwd, then from the checkpoint dir).
        `weights`: the moving average or the trained parameters (checkpoint.load_for_inference).
        `warmup`: True (or 'all') compiles every bucketed shape at load, 'single' those of one query
        (an interactive user), see `warm_up`; `compile_cache` (default COMPILE_CACHE when warming up) is
        the persistent compilation cache directory, so a later load reads the programs instead."""
        from sinvig_jax import loading

        loaded = loading.load(checkpoint_dir, tokenizer_path=tokenizer_path, which=which, weights=weights)
        step = loaded.step
        agent = cls(loaded.config, loaded.variables, loaded.tokenizer, name=f"{checkpoint_dir}@{step}", **options)
        agent.step_loaded = step
        if warmup:
            use_compile_cache(compile_cache)
            agent.warm_up(batch_sizes=(1,) if warmup == "single" else None)
        return agent

    @classmethod
    def random(cls, config, tokenizer: tk.Tokenizer, *, seed: int = 0, **options) -> Agent:
        """An agent with freshly initialised weights (benchmarks and tests)."""
        from sinvig_jax.loading import resolve_turn_markers
        from sinvig_jax.models import build_model, init_variables

        config = config.copy_and_resolve_references()  # the caller's config stays as it was
        resolve_turn_markers(config, tokenizer)  # a model that finds the utterances needs this tokenizer's markers
        variables = jax.jit(lambda r: init_variables(build_model(config.model), r))(jax.random.key(seed))
        options.setdefault("name", f"random{seed}")
        return cls(config, variables, tokenizer, **options)

    def warm_up(self, batch_sizes: Sequence[int] | None = None, text_lengths: Sequence[int] | None = None,
                roles: Sequence[str] = ("stop", "ask", "ground"), progress: Callable[[str], None] | None = None,
                timings: dict[tuple[str, int, int], float] | None = None) -> dict[str, float]:
        """Compiles (and runs once, on dummy inputs) the programs that role calls on image features use,
        for every batch bucket in `batch_sizes` (default: all of `batch_buckets`) and encoder-length
        bucket in `text_lengths` (default: all of `enc_buckets`), so that no later query waits for a
        compile. Each value is rounded up to its bucket. `roles`: any of 'stop', 'ask' (also the Oracle
        and captions: the same text program) and 'ground'. Returns {'programs': n, 'seconds': s}; with a
        persistent compilation cache (`use_compile_cache`) a later process reads them from disk.
        `timings`: a dict to fill with each warm program's seconds (the faster of two more runs), keyed
        (role, batch, text length), ('image', batch, 0) for the image features: the cost table of
        `cheapest_cover` (the service's batcher)."""
        t0 = time.perf_counter()

        def timed(key, fn, ready=lambda out: out):
            """fn()'s first (compiling) result; with `timings`, its seconds as the faster of two more runs."""
            first = fn()
            jax.block_until_ready(ready(first))
            if timings is not None:
                best = math.inf
                for _ in range(2):
                    t = time.perf_counter()
                    jax.block_until_ready(ready(fn()))
                    best = min(best, time.perf_counter() - t)
                timings[key] = best
            return first

        unknown = set(roles) - {"stop", "ask", "ground"}
        if unknown:
            raise ValueError(f"unknown roles {sorted(unknown)}: use stop, ask, ground")
        batches = sorted({bucket(min(int(b), self.max_batch), self.batch_buckets)
                          for b in (batch_sizes or self.batch_buckets)})
        lengths = sorted({bucket(min(int(n), self.max_enc_len), self.enc_buckets)
                          for n in (text_lengths or self.enc_buckets)})
        calls = {"stop": lambda f, e: self.role.stop_prob(self.variables, f, e),
                 "ask": self._text_fn,
                 "ground": lambda f, e: self.role.generate(self.variables, f, e, kind="box",
                                                           beam_size=self.beam_size)[0]}
        gray = PreparedImage(Image.new("RGB", (self.image_size, self.image_size), (128, 128, 128)))
        programs = 0
        for b in batches:
            feats = timed(("image", b, 0), lambda b=b: self.image_features([gray] * b), lambda f: f.feats)
            feats = self._placed(feats)  # as `_run` passes them
            programs += 1
            for n in lengths:
                tokens = np.zeros((b, n), np.int32)
                tokens[:, :4] = tk.BOS_ID  # a few real positions, the rest padding (as a short prompt)
                enc = self.place(tokens)
                for r in roles:
                    timed((r, b, n), lambda r=r, feats=feats, enc=enc: calls[r](feats, enc))
                    programs += 1
                if progress:
                    progress(f"warm-up: batch {b}, text {n} ({time.perf_counter() - t0:.1f} s)")
        return {"programs": programs, "seconds": time.perf_counter() - t0}

    # -- plumbing ---------------------------------------------------------------------------------------
    def image_features(self, images: Sequence[ImageLike]) -> ImageFeatures:
        """This model's image features of each image (on the device), for the batched roles' `features=`:
        computed once, reused by every role call on the same images. Only valid for agents with the
        same model and weights."""
        ims = self._images(images)
        parts = []
        for start in range(0, len(ims), self.max_batch):
            chunk = ims[start:start + self.max_batch]
            n, b = len(chunk), bucket(len(chunk), self.batch_buckets)
            # padding rows repeat the first image (valid inputs, dropped)
            pixels = np.stack([chunk[i if i < n else 0].pixels(self.image_size) for i in range(b)])
            feats = self.role.image_features(self.variables, self.place(pixels))
            parts.append(feats.take(np.arange(n)))
        return ImageFeatures.concatenate(parts)

    def _run(self, fn: Callable[[ImageFeatures, jax.Array], Any], images: Sequence[PreparedImage],
             prompt_list: Sequence[prompts.Prompt], features: ImageFeatures | None = None) -> list[np.ndarray]:
        """fn(image features [b], enc_tokens [b,L]) over chunks of <= max_batch rows padded to buckets;
        returns fn's outputs (numpy, leading axis = queries) concatenated over chunks. `features`: one
        row per query (else computed here, per chunk)."""
        enc = [prompts.encode_prompt(self.tokenizer, p, self.max_enc_len) for p in prompt_list]
        if features is not None and len(features) != len(enc):
            raise AgentInputError(f"features hold {len(features)} rows for {len(enc)} queries")
        outs: list[list[np.ndarray]] = []
        for start in range(0, len(enc), self.max_batch):
            ids = enc[start:start + self.max_batch]
            n, b = len(ids), bucket(len(ids), self.batch_buckets)
            length = bucket(max(map(len, ids)), self.enc_buckets)
            tokens = np.zeros((b, length), np.int32)
            # padding rows repeat the first query (valid inputs, results dropped)
            rows = [start + (i if i < n else 0) for i in range(b)]
            for i, r in enumerate(rows):
                tokens[i, :len(enc[r])] = enc[r]
            feats = self.image_features([images[r] for r in rows]) if features is None else features.take(rows)
            result = fn(self._placed(feats), self.place(tokens))
            result = result if isinstance(result, tuple) else (result,)
            outs.append([np.asarray(r)[:n] for r in result])
        return [np.concatenate(parts) for parts in zip(*outs, strict=True)]

    def _decode_text(self, tokens: np.ndarray) -> list[str]:
        tokens = np.where(tokens < self.tokenizer.vocab_size, tokens, tk.UNK_ID)  # RoleModel masks them anyway
        return [" ".join(self.tokenizer.decode(row).split()) or EMPTY_UTTERANCE for row in tokens]

    def _text_fn(self, images, enc):
        return self.role.generate(self.variables, images, enc, kind="text", beam_size=self.beam_size,
                                  max_len=self.max_text_len)[0]

    def _dialogue_prompts(self, task: Task, requests, turns, **extra) -> list[prompts.Prompt]:
        return [prompts.build_prompt(task, request=_text(r, "request"), turns=_turns(t),
                                     **{k: v[i] for k, v in extra.items()})
                for i, (r, t) in enumerate(zip(requests, turns, strict=True))]

    @staticmethod
    def _images(images: Sequence[ImageLike]) -> list[PreparedImage]:
        if isinstance(images, (str, bytes, np.ndarray, Image.Image, PreparedImage)):
            raise AgentInputError("batched calls take a list of images")
        return [prepare_image(im) for im in images]

    @staticmethod
    def _region_bins(images: Sequence[PreparedImage], boxes) -> list[np.ndarray]:
        return [tk.box_to_bins(b, im.width, im.height) for im, b in zip(images, boxes, strict=True)]

    # -- batched roles ----------------------------------------------------------------------------------
    # `features`: optional `image_features` of `images` (one row per query), see the module docstring.
    def stop_batch(self, images: Sequence[ImageLike], requests: Sequence[str], turns: Sequence[Turns], *,
                   features: ImageFeatures | None = None) -> np.ndarray:
        """p("yes, it is clear") per query: float32 [B]."""
        _same_length(images=images, requests=requests, turns=turns)
        ims = self._images(images)
        fn = lambda i, e: self.role.stop_prob(self.variables, i, e)  # noqa: E731
        return self._run(fn, ims, self._dialogue_prompts(Task.STOP, requests, turns),
                         features)[0].astype(np.float32)

    def ask_batch(self, images: Sequence[ImageLike], requests: Sequence[str], turns: Sequence[Turns], *,
                  features: ImageFeatures | None = None) -> list[str]:
        """The Questioner's next question per query."""
        _same_length(images=images, requests=requests, turns=turns)
        ims = self._images(images)
        ps = self._dialogue_prompts(Task.QUESTIONER, requests, turns)
        return self._decode_text(self._run(self._text_fn, ims, ps, features)[0])

    def ground_batch(self, images: Sequence[ImageLike], requests: Sequence[str], turns: Sequence[Turns], *,
                     features: ImageFeatures | None = None) -> np.ndarray:
        """The Guesser's box per query: float32 [B, 4] pixel xyxy of each ORIGINAL image."""
        _same_length(images=images, requests=requests, turns=turns)
        ims = self._images(images)
        fn = lambda i, e: self.role.generate(self.variables, i, e, kind="box", beam_size=self.beam_size)[0]  # noqa: E731
        tokens = self._run(fn, ims, self._dialogue_prompts(Task.GUESSER, requests, turns), features)[0]
        return box_tokens_to_pixels(tokens, np.stack([im.size for im in ims]))

    def answer_batch(self, images: Sequence[ImageLike], requests: Sequence[str], turns: Sequence[Turns],
                     questions: Sequence[str], target_boxes: Sequence[Sequence[float]], *,
                     features: ImageFeatures | None = None) -> list[str]:
        """The Oracle's answer to each pending question, knowing the target box (pixel xyxy)."""
        _same_length(images=images, requests=requests, turns=turns, questions=questions, target_boxes=target_boxes)
        ims = self._images(images)
        extra = {"question": [_text(q, "question") for q in questions],
                 "region_bins": self._region_bins(ims, target_boxes)}
        ps = self._dialogue_prompts(Task.ORACLE_ANSWER, requests, turns, **extra)
        return self._decode_text(self._run(self._text_fn, ims, ps, features)[0])

    def request_batch(self, images: Sequence[ImageLike], target_boxes: Sequence[Sequence[float]], *,
                      features: ImageFeatures | None = None) -> list[str]:
        """The Oracle's initial request for each target box (pixel xyxy)."""
        _same_length(images=images, target_boxes=target_boxes)
        ims = self._images(images)
        ps = [prompts.build_prompt(Task.ORACLE_REQUEST, region_bins=b) for b in self._region_bins(ims, target_boxes)]
        return self._decode_text(self._run(self._text_fn, ims, ps, features)[0])

    def caption_batch(self, images: Sequence[ImageLike], *, features: ImageFeatures | None = None) -> list[str]:
        ims = self._images(images)
        ps = [prompts.build_prompt(Task.CAPTION)] * len(ims)
        return self._decode_text(self._run(self._text_fn, ims, ps, features)[0])

    def encoder_tokens(self, task: Task | str, request: str = "", turns: Turns = (), *,
                       question: str | None = None, target_box=None, image: ImageLike | None = None) -> np.ndarray:
        """The exact encoder token ids a role sees (for logs, tests and people)."""
        bins = None
        if target_box is not None:
            im = prepare_image(image)
            bins = tk.box_to_bins(target_box, im.width, im.height)
        task = Task(task)
        kw = {} if task in (Task.CAPTION, Task.ORACLE_REQUEST) else {"request": _text(request, "request"),
                                                                      "turns": _turns(turns)}
        p = prompts.build_prompt(task, question=question, region_bins=bins, **kw)
        return prompts.encode_prompt(self.tokenizer, p, self.max_enc_len)

    # -- single queries ---------------------------------------------------------------------------------
    def stop(self, image: ImageLike, request: str, turns: Turns = ()) -> tuple[bool, float]:
        """(is it clear?, p_yes) with the agent's threshold."""
        p = float(self.stop_batch([image], [request], [turns])[0])
        return p >= self.stop_threshold, p

    def ask(self, image: ImageLike, request: str, turns: Turns = ()) -> str:
        return self.ask_batch([image], [request], [turns])[0]

    def ground(self, image: ImageLike, request: str, turns: Turns = ()) -> np.ndarray:
        """float32 [4] pixel xyxy box of the original image."""
        return self.ground_batch([image], [request], [turns])[0]

    def answer(self, image: ImageLike, request: str, turns: Turns, question: str, target_box) -> str:
        return self.answer_batch([image], [request], [turns], [question], [target_box])[0]

    def request(self, image: ImageLike, target_box) -> str:
        return self.request_batch([image], [target_box])[0]

    def caption(self, image: ImageLike) -> str:
        return self.caption_batch([image])[0]

    def step(self, image: ImageLike, request: str, turns: Turns = ()) -> AgentReply:
        """One interaction step: stop prediction, then a question (not clear and fewer than max_turns
        questions so far) or the final box; both calls share one image-feature computation."""
        t0 = time.perf_counter()
        image, turns = prepare_image(image), _turns(turns)
        query, feats = ([image], [request], [turns]), self.image_features([image])
        p_yes = float(self.stop_batch(*query, features=feats)[0])
        if p_yes >= self.stop_threshold or len(turns) >= self.max_turns:
            box = self.ground_batch(*query, features=feats)[0]
            return AgentReply("box", None, box, p_yes, time.perf_counter() - t0, turns)
        question = self.ask_batch(*query, features=feats)[0]
        return AgentReply("question", question, None, p_yes, time.perf_counter() - t0, turns)

    def correct(self, image: ImageLike, request: str, turns: Turns, previous_box, user_text: str) -> AgentReply:
        """Online correction: `user_text`, said after the final box `previous_box`, is appended to the
        history as a (CORRECTION_QUESTION, user_text) turn and the agent grounds again. The reply's
        `turns` is the new history (pass it to the next `correct`)."""
        t0 = time.perf_counter()
        image = prepare_image(image)
        _check_inside(previous_box, image.width, image.height)
        new_turns = correction_turns(turns, user_text)
        box = self.ground(image, request, new_turns)
        return AgentReply("box", None, box, None, time.perf_counter() - t0, new_turns)
