"""Examples of the tabletop world: scene + target + request + scripted dialogue + caption -> Record.

Every example draws from its own stream `default_rng([seed, split id, index])`, so any slice of any
split can be generated alone, in parallel or resumed, and the same seed gives byte-identical records.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import re
import time
from collections.abc import Iterator

import numpy as np

from data_pipelines.tabletop import annotator, language, vocab
from data_pipelines.tabletop.annotator import Turn
from data_pipelines.tabletop.config import (
    ABSENT_FIELDS,
    HRI_SUBSETS,
    LABELED_SPLITS,
    SPLIT_IDS,
    SPLITS,
    TRAINING_SPLITS,
    TWINS_FILE,
    WorldConfig,
)
from data_pipelines.tabletop.scene import ObjectSpec, Scene, layout, render
from data_pipelines.tabletop.semantics import Description, answer_kind, match

SOURCE = "tabletop"
META_VERSION = 1
_MAX_ATTEMPTS = 300


@dataclasses.dataclass
class Example:
    split: str
    index: int
    scene: Scene
    target: int = -1
    style: str | None = None
    hri_subset: str | None = None
    mode: str | None = None  # attr | gesture | afford | selector
    request_desc: Description | None = None
    request: str = ""
    turns: list[Turn] = dataclasses.field(default_factory=list)
    caption: str = ""
    candidates0: list[int] = dataclasses.field(default_factory=list)
    seed: int = 0

    @property
    def labeled(self) -> bool:
        return self.target >= 0

    @property
    def ambiguous(self) -> bool:
        return len(self.candidates0) >= 2

    @property
    def heldout_combo(self) -> bool:
        o = self.scene.objects[self.target] if self.labeled else None
        return o is not None and (o.colour, o.category) in vocab.HELDOUT_COMBOS

    def meta(self) -> dict:
        m = {"world": "tabletop", "version": META_VERSION, "split": self.split, "index": self.index,
             "seed": self.seed, "scene": self.scene.to_meta()}
        if self.labeled:
            m.update({
                "style": self.style, "hri_subset": self.hri_subset, "mode": self.mode,
                "request_desc": self.request_desc.to_json(), "candidates0": list(self.candidates0),
                "ambiguous": self.ambiguous, "heldout_style": self.style == vocab.HELDOUT_STYLE,
                "heldout_combo": self.heldout_combo, "dialogue": [t.to_json() for t in self.turns],
            })
        return m

    def to_record(self):
        from data_pipelines.records import Record

        return Record(
            image=self.scene.png(), width=self.scene.width, height=self.scene.height,
            image_id=f"{self.split}-{self.index:06d}", boxes=self.scene.boxes(),
            labels=[o.category for o in self.scene.objects] if self.labeled else [],
            target=self.target, request=self.request, turns=[(t.q_text, t.a_text) for t in self.turns],
            caption=self.caption, source=SOURCE, meta=self.meta())


# -- one example ---------------------------------------------------------------------------------


def example_rng(cfg: WorldConfig, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, SPLIT_IDS[split], index])


def generate_example(cfg: WorldConfig, split: str, index: int) -> Example:
    """The index-th example of a split (deterministic in cfg.seed, split and index)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    rng = example_rng(cfg, split, index)
    hri = HRI_SUBSETS[min(index // max(cfg.n_hri_per_subset, 1), 2)] if split == "hri" else None
    labeled = split in LABELED_SPLITS

    if hri == "scene":
        mode = "attr"
    elif hri == "human":
        mode = "gesture"
    elif hri == "language":
        mode = "selector" if rng.random() < 0.6 else "afford"
    elif split == "refer" and (cfg.p_refer_selector or cfg.p_refer_gesture):
        r = rng.random()  # no draw without the knobs: the attribute-only refer split stays as it was
        mode = ("selector" if r < cfg.p_refer_selector else
                "gesture" if r < cfg.p_refer_selector + cfg.p_refer_gesture else "attr")
    elif not labeled or split == "refer":
        mode = "attr"
    else:
        r = rng.random()
        mode = ("gesture" if r < cfg.p_gesture else "selector" if r < cfg.p_gesture + cfg.p_selector_request
                else "afford" if r < cfg.p_gesture + cfg.p_selector_request + cfg.p_affordance_request else "attr")
    ambiguous = {"attr": rng.random() < cfg.p_ambiguous, "afford": True, "selector": False, "gesture": None}[mode]
    if hri is not None:
        ambiguous = True if mode == "attr" else ambiguous
    if split == "refer":
        ambiguous = False  # the request alone picks the target: no dialogue
    style = None
    if labeled:
        styles = vocab.TRAIN_STYLES if split in TRAINING_SPLITS else vocab.STYLES
        style = styles[int(rng.integers(len(styles)))]
    allow_heldout = split not in TRAINING_SPLITS and (split != "unlabeled" or cfg.heldout_in_unlabeled)
    force_heldout = split in ("val", "test", "hri") and rng.random() < cfg.p_heldout_target

    for _ in range(_MAX_ATTEMPTS):
        ex = _attempt(cfg, rng, split, index, mode, ambiguous, style, hri, allow_heldout, force_heldout)
        if ex is not None:
            return ex
    raise RuntimeError(f"could not generate {split}[{index}] in {_MAX_ATTEMPTS} attempts")


def _random_colour(rng, cat: str, allow_heldout: bool) -> str:
    while True:
        c = vocab.COLOUR_NAMES[int(rng.integers(len(vocab.COLOUR_NAMES)))]
        if allow_heldout or (c, cat) not in vocab.HELDOUT_COMBOS:
            return c


def _object_specs(cfg, rng, mode, ambiguous, hri, allow_heldout, force_heldout) -> tuple[list[ObjectSpec], int]:
    """Object kinds for a scene where several objects share the target's category; returns (specs, target)."""
    cats = vocab.CATEGORY_NAMES
    lo, hi = (6, 8) if hri == "scene" else (cfg.min_objects, cfg.max_objects)
    n_obj = int(rng.integers(lo, hi + 1))
    if force_heldout:
        colour, cat = vocab.HELDOUT_COMBOS[int(rng.integers(len(vocab.HELDOUT_COMBOS)))]
    else:
        pool = [c for a in vocab.AFFORDANCES.values() for c in a["categories"]] if mode == "afford" else cats
        cat = pool[int(rng.integers(len(pool)))]
        colour = _random_colour(rng, cat, allow_heldout)
    if mode == "afford":
        n_same = int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
    elif ambiguous or mode == "selector":
        n_same = int(rng.choice([2, 3, 4], p=[0.4, 0.4, 0.2]))
    else:
        n_same = int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
    n_obj = max(n_obj, n_same + 1)
    size = lambda: vocab.SIZES[int(rng.integers(2))]  # noqa: E731
    group = [ObjectSpec(cat, colour, size())]
    for _ in range(n_same - 1):
        if rng.random() < 0.35:
            c = group[int(rng.integers(len(group)))].colour
        else:
            c = _random_colour(rng, cat, allow_heldout)
        group.append(ObjectSpec(cat, c, size()))
    others = []
    partners = [c for a in vocab.AFFORDANCES.values() if cat in a["categories"] for c in a["categories"] if c != cat]
    for k in range(n_obj - n_same):
        if mode == "afford" and k < 2 and partners:
            oc = partners[int(rng.integers(len(partners)))]
        elif rng.random() < 0.8:
            rest = [c for c in cats if c != cat]
            oc = rest[int(rng.integers(len(rest)))]
        else:
            oc = cats[int(rng.integers(len(cats)))]
        others.append(ObjectSpec(oc, _random_colour(rng, oc, allow_heldout), size()))
    specs = group + others
    perm = rng.permutation(len(specs))
    return [specs[int(i)] for i in perm], int(np.argmax(perm == 0))


def _attempt(cfg, rng, split, index, mode, ambiguous, style, hri, allow_heldout, force_heldout) -> Example | None:
    specs, target = _object_specs(cfg, rng, mode, ambiguous, hri, allow_heldout, force_heldout)
    hard = hri == "scene"
    objects = layout(rng, cfg, specs, max_overlap=0.5 if hard else None)
    if objects is None:
        return None
    scene = Scene(cfg.image_size, cfg.image_size, objects)
    if hard:
        n_clutter, sigma = int(rng.integers(8, 17)), rng.uniform(4, 8)
    else:
        n_clutter = int(rng.integers(2, 9)) if rng.random() < cfg.p_clutter else 0
        sigma = rng.uniform(1, 5)
    ok = render(rng, cfg, scene, gesture_target=target if mode == "gesture" else None, n_clutter=n_clutter,
                noise_sigma=sigma, min_visible=0.45 if hard else None)
    if not ok:
        return None
    if split not in LABELED_SPLITS:
        return Example(split, index, scene, seed=cfg.seed)
    desc = annotator.choose_request(scene, target, rng, mode, ambiguous)
    if desc is None:
        return None
    cands = match(scene, desc)
    if target not in cands or (split == "refer" and len(cands) != 1):  # refer: the request alone decides
        return None
    turns = annotator.script_dialogue(scene, target, cands, style, rng, cfg.max_turns)
    if turns is None:
        return None
    return Example(split, index, scene, target, style, hri, mode, desc,
                   language.render_request(scene, desc, style, rng), turns,
                   language.render_caption(scene, rng), cands, cfg.seed)


def generate_split(cfg: WorldConfig, split: str, start: int = 0, stop: int | None = None) -> Iterator[Example]:
    for i in range(start, cfg.n(split) if stop is None else stop):
        yield generate_example(cfg, split, i)


# -- the dataset on disk -------------------------------------------------------------------------


def _record_bytes(args) -> tuple[bytes, dict]:
    cfg, split, i = args
    ex = generate_example(cfg, split, i)
    return ex.to_record().to_bytes(), _summary(ex)


def _summary(ex: Example) -> dict:
    s = {"n_objects": len(ex.scene.objects), "clutter": ex.scene.n_clutter > 0}
    if ex.labeled:
        s.update({"ambiguous": ex.ambiguous, "turns": len(ex.turns), "style": ex.style, "mode": ex.mode,
                  "topics": [t.question.topic for t in ex.turns], "kinds": [t.question.kind for t in ex.turns],
                  "answers": [answer_kind(t.to_json()) for t in ex.turns],
                  "heldout_combo": ex.heldout_combo, "hri_subset": ex.hri_subset,
                  "n_candidates0": len(ex.candidates0),
                  "text": [ex.request, *[x for t in ex.turns for x in (t.q_text, t.a_text)], *_sentences(ex.caption)]})
    return s


def _sentences(text: str) -> list[str]:
    return [s.strip() + ("" if s.strip().endswith((".", "!", "?")) else ".")
            for s in re.split(r"(?<=[.!?])\s+", text) if s.strip()]


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9']+", text.lower())


class _SplitStats:
    def __init__(self):
        self.n = 0
        self.c = collections.Counter()
        self.objects = collections.Counter()
        self.turns = collections.Counter()
        self.topics = collections.Counter()
        self.answers = collections.Counter()
        self.styles = collections.Counter()
        self.modes = collections.Counter()
        self.hri = collections.Counter()

    def add(self, s: dict):
        self.n += 1
        self.objects[s["n_objects"]] += 1
        self.c["clutter"] += s["clutter"]
        if "turns" in s:
            self.c["ambiguous"] += s["ambiguous"]
            self.c["turns"] += s["turns"]
            self.c["heldout_combo"] += s["heldout_combo"]
            self.c["candidates0"] += s["n_candidates0"]
            self.turns[s["turns"]] += 1
            self.topics.update(s["topics"])
            self.answers.update(s["answers"])
            self.c["with_no"] += "no" in s["answers"]
            self.styles[s["style"]] += 1
            self.modes[s["mode"]] += 1
            if s["hri_subset"]:
                self.hri[s["hri_subset"]] += 1

    def to_json(self) -> dict:
        d = {"count": self.n, "object_count_hist": _hist(self.objects),
             "clutter_rate": round(self.c["clutter"] / max(self.n, 1), 4)}
        if self.styles:
            d.update({
                "ambiguity_rate": round(self.c["ambiguous"] / self.n, 4),
                "mean_turns": round(self.c["turns"] / self.n, 4),
                "mean_initial_candidates": round(self.c["candidates0"] / self.n, 4),
                "turns_hist": _hist(self.turns), "question_topics": _hist(self.topics),
                "answer_kinds": _hist(self.answers), "dialogues_with_no": self.c["with_no"],
                "styles": _hist(self.styles), "request_modes": _hist(self.modes),
                "heldout_combo_targets": self.c["heldout_combo"],
            })
            if self.hri:
                d["hri_subsets"] = _hist(self.hri)
        return d


def _hist(c: collections.Counter) -> dict:
    return {str(k): c[k] for k in sorted(c)}


class WorldMismatchError(ValueError):
    """Writing some splits of a world generated under other values of the fields the rest depend on."""


def _config_json(cfg) -> dict:
    """A WorldConfig (or its stats.json form) as JSON values, so tuples and lists compare equal; a
    stats.json from before a field of ABSENT_FIELDS existed gets the value its absence means."""
    if dataclasses.is_dataclass(cfg):
        return json.loads(json.dumps(dataclasses.asdict(cfg)))
    return json.loads(json.dumps({**ABSENT_FIELDS, **cfg})) if cfg else {}


def _read_stats(out_dir: str) -> dict | None:
    path = os.path.join(out_dir, "stats.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _changed_fields(old: dict, new: dict) -> list[str]:
    """The config fields (JSON form) whose values differ, absent ones included."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def stale_splits(out_dir: str | os.PathLike, cfg: WorldConfig) -> list[str]:
    """The splits that `write_dataset(out_dir, cfg)` would write differently from what `out_dir` holds:
    missing, of another size, or generated under other values of their own knobs; every split when a
    field they share differs or there is no stats.json."""
    out_dir = os.fspath(out_dir)
    old = _read_stats(out_dir)
    if old is None:
        return list(SPLITS)
    changed = _changed_fields(_config_json(old.get("config", {})), _config_json(cfg))
    owner = WorldConfig.field_splits()
    if any(k not in owner for k in changed):
        return list(SPLITS)
    return [split for split in SPLITS
            if not os.path.exists(os.path.join(out_dir, f"{split}.arrayrecord"))
            or (split == "train" and cfg.twin_turns and not os.path.exists(os.path.join(out_dir, TWINS_FILE)))
            or old.get("splits", {}).get(split, {}).get("count") != cfg.n(split)
            or any(owner[k] == split for k in changed)]


def write_dataset(out_dir: str | os.PathLike, cfg: WorldConfig, splits=SPLITS, *, workers: int = 1,
                  progress: bool = True) -> dict:
    """Writes `<split>.arrayrecord` for each split, `corpus.txt` (train text) and `stats.json`.

    Writing some splits only keeps the others and their stats: `cfg` must then agree with the existing
    stats.json on every field that shapes a split not written (WorldConfig.field_splits), except the
    sizes of those splits, which stay as they were. The corpus is rewritten with 'train' only."""
    from data_pipelines.records import write_records

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    stats = {"config": _config_json(cfg), "splits": {}}
    old = _read_stats(out_dir) if set(splits) != set(SPLITS) else None
    if old is not None:  # check before writing anything
        old_cfg = _config_json(old.get("config", {}))
        owner = WorldConfig.field_splits()
        kept_sizes = {WorldConfig.size_field(split) for split in SPLITS if split not in splits}
        diff = [k for k in _changed_fields(old_cfg, stats["config"])
                if owner.get(k) not in splits and k not in kept_sizes]
        if diff:
            changes = ", ".join(f"{k} {old_cfg.get(k)} -> {stats['config'].get(k)}" for k in diff)
            if all(k in owner for k in diff):
                shaped = ", ".join(sorted({owner[k] for k in diff}, key=SPLITS.index))
                fix = f"which shapes {shaped} (not being written): write {shaped} too"
            else:
                fix = "which every split depends on: regenerate all splits"
            raise WorldMismatchError(f"{out_dir} was generated with another WorldConfig ({changes}), {fix}, keep "
                                     "the old values, or use another --out")
        stats["config"].update({k: old_cfg[k] for k in kept_sizes if k in old_cfg})
    _forget_splits(out_dir, splits, old)
    corpus: list[str] = []
    split_words: dict[str, list[str]] = {}
    t_start = time.time()
    pool = None
    if workers > 1:
        import multiprocessing

        pool = multiprocessing.get_context("spawn").Pool(workers)
    try:
        for split in splits:
            t0 = time.time()
            st = _SplitStats()
            jobs = [(cfg, split, i) for i in range(cfg.n(split))]
            it = pool.imap(_record_bytes, jobs, chunksize=16) if pool else map(_record_bytes, jobs)
            if progress:
                from tqdm import tqdm

                it = tqdm(it, total=len(jobs), desc=split, unit="ex")
            seen: set[str] = set()

            def records(it=it, st=st, split=split, seen=seen):
                for raw, s in it:
                    st.add(s)
                    if "text" in s:
                        seen.update(w for line in s["text"] for w in words(line))
                        if split == "train":
                            corpus.extend(s["text"])
                    yield _Raw(raw)

            n = write_records(os.path.join(out_dir, f"{split}.arrayrecord"), records())
            assert n == len(jobs)
            split_words[split] = sorted(seen)
            stats["splits"][split] = {**st.to_json(), "seconds": round(time.time() - t0, 2)}
            if split == "train":
                stats["splits"][split]["twins"] = _write_twins(out_dir, cfg)
    finally:
        if pool:
            pool.close()
            pool.join()
    if "train" in splits:
        with open(os.path.join(out_dir, "corpus.txt.tmp"), "w") as f:
            f.writelines(line.lower() + "\n" for line in corpus)
        os.replace(os.path.join(out_dir, "corpus.txt.tmp"), os.path.join(out_dir, "corpus.txt"))
        stats["corpus_lines"] = len(corpus)
    if old is not None:  # some splits written: merge with the others
        stats = {**old, **stats, "splits": {**old.get("splits", {}), **stats["splits"]}}
        split_words = {**old.get("split_words", {}), **split_words}
    stats["split_words"] = split_words
    for k in ("vocabulary_size_train", "vocabulary_size_all", "words_not_in_train"):
        stats.pop(k, None)
    if set(split_words) >= set(stats["splits"]):  # else a world written before split_words: unknown
        all_words = set().union(*split_words.values())
        train_words = set(split_words.get("train", ()))
        stats.update({"vocabulary_size_train": len(train_words), "vocabulary_size_all": len(all_words),
                      "words_not_in_train": sorted(all_words - train_words)})
    stats.update({
        "seconds": round(time.time() - t_start, 2),
        "heldout_style": vocab.HELDOUT_STYLE,
        "train_styles": list(vocab.TRAIN_STYLES),
        "heldout_combos": [list(p) for p in vocab.HELDOUT_COMBOS],
        "categories": list(vocab.CATEGORY_NAMES),
        "colours": list(vocab.COLOUR_NAMES),
    })
    _write_stats(out_dir, stats)
    return stats


def _write_stats(out_dir: str, stats: dict) -> None:
    path = os.path.join(out_dir, "stats.json")
    with open(path + ".tmp", "w") as f:
        json.dump(stats, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path + ".tmp", path)


def _forget_splits(out_dir: str, splits, old: dict | None) -> None:
    """Before any split is written: stats.json stops vouching for the splits about to be rewritten (and
    for the corpus and twins, with train), so a write killed midway leaves a world whose stats.json does
    not describe files from another run: `stale_splits` then names those splits again. Rewriting every
    split removes stats.json (the new one is written at the end)."""
    path = os.path.join(out_dir, "stats.json")
    if old is None:
        if os.path.exists(path):
            os.remove(path)
        return
    kept = {**old, "splits": {k: v for k, v in old.get("splits", {}).items() if k not in splits},
            "split_words": {k: v for k, v in old.get("split_words", {}).items() if k not in splits}}
    _write_stats(out_dir, kept)


def _write_twins(out_dir: str, cfg: WorldConfig) -> dict:
    """`twins.arrayrecord` from the train split just written (twins.py), or none (and an older one
    removed) when cfg.twin_turns is ''; returns its counts for stats.json."""
    from data_pipelines.tabletop import twins

    path = os.path.join(out_dir, TWINS_FILE)
    if not cfg.twin_turns:
        if os.path.exists(path):
            os.remove(path)
        return {"count": 0}
    return twins.write_twins(os.path.join(out_dir, "train.arrayrecord"), path, which=cfg.twin_turns,
                             seed=cfg.seed, max_turns=cfg.max_turns)


class _Raw:
    """Already-serialised record bytes, passed through `write_records` unchanged."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data
