"""Sizes and knobs of the tabletop world; `WorldConfig()` is the default dataset, `.small()` the test one."""

from __future__ import annotations

import dataclasses

# 'refer' (appended last so the other splits' seeds stay put) is the world's RefCOCO: train-split scenes
# with an unambiguous referring request and no dialogue, grounding data mixed into every round.
SPLITS: tuple[str, ...] = ("train", "val", "test", "unlabeled", "hri", "refer")
LABELED_SPLITS: tuple[str, ...] = ("train", "val", "test", "hri", "refer")
TRAINING_SPLITS: tuple[str, ...] = ("train", "refer")  # training styles only, no held-out combos
HRI_SUBSETS: tuple[str, ...] = ("scene", "human", "language")
# Fixed ids mixed into every example's seed: (seed, split id, index) -> independent streams.
SPLIT_IDS: dict[str, int] = {name: i for i, name in enumerate(SPLITS)}
# WorldConfig fields that shape one split only (besides the sizes, n_<split>): rewriting that split alone
# under new values keeps the world consistent.
SPLIT_ONLY_KNOBS: dict[str, tuple[str, ...]] = {"refer": ("p_refer_selector", "p_refer_gesture"),
                                                 "train": ("twin_turns",)}
# which turns of a dialogue get a counterfactual twin (twins.py): the last yes / no one, every yes / no
# one, every one; WorldConfig.twin_turns may also be "" (no twins)
TWIN_TURNS: tuple[str, ...] = ("last", "yn", "all")
TWINS_FILE = "twins.arrayrecord"  # a world's twins of its train split
# Fields added after worlds were written, with the value their absence from an older stats.json means
# (a field whose default changed when it was added, like p_refer_selector, is not listed: it is stale).
ABSENT_FIELDS: dict[str, object] = {"twin_turns": ""}


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    seed: int = 0
    image_size: int = 96
    supersample: int = 2  # render at this multiple, then box-downsample (anti-aliasing)

    # split sizes; hri is per subset (3 subsets)
    n_train: int = 4000
    n_val: int = 300
    n_test: int = 500
    n_unlabeled: int = 5000
    n_hri_per_subset: int = 50
    n_refer: int = 8000

    min_objects: int = 3
    max_objects: int = 7
    small_px: tuple[int, int] = (16, 20)  # longer side at 96 px, scaled with image_size
    large_px: tuple[int, int] = (25, 31)
    min_visible_frac: float = 0.6  # occluded objects keep at least this much of their mask
    max_pair_overlap: float = 0.3  # box overlap allowed when placing (fraction of the smaller box)

    p_ambiguous: float = 0.9  # the initial request matches 2+ objects
    p_gesture: float = 0.1
    p_clutter: float = 0.4
    p_selector_request: float = 0.08  # ordinal / relational requests in the common splits
    p_affordance_request: float = 0.06
    # the refer split's requests (all unambiguous): shares of ordinal / relational selectors ('the second
    # cup from the left', 'the cup near the bowl') and of pointing gestures, the rest attributes (0.2:
    # about RefCOCO's share of relational expressions; 0 and 0: attributes only)
    p_refer_selector: float = 0.2
    p_refer_gesture: float = 0.0
    p_heldout_target: float = 0.2  # val/test: fraction of targets drawn from the held-out combos
    heldout_in_unlabeled: bool = True  # the self-evolution pool may show held-out combos
    max_turns: int = 5
    # twins.arrayrecord, written with train: counterfactual twins of the train dialogues at these turns
    # (data_pipelines/tabletop/twins.py: the 'last' yes / no turn, every 'yn' turn, 'all' turns; '' none).
    # A world written without them gets them from `--update`.
    twin_turns: str = "last"

    def __post_init__(self):
        if self.twin_turns not in ("", *TWIN_TURNS):
            raise ValueError(f"twin_turns {self.twin_turns!r}: expected '' or one of {TWIN_TURNS}")
        shares = (self.p_refer_selector, self.p_refer_gesture)
        if min(shares) < 0 or sum(shares) > 1:
            raise ValueError(f"p_refer_selector {self.p_refer_selector} and p_refer_gesture {self.p_refer_gesture} "
                             "must be >= 0 and sum to at most 1 (shares of the refer split's requests)")

    def n(self, split: str) -> int:
        if split == "hri":
            return 3 * self.n_hri_per_subset
        return {"train": self.n_train, "val": self.n_val, "test": self.n_test,
                "unlabeled": self.n_unlabeled, "refer": self.n_refer}[split]

    @staticmethod
    def size_field(split: str) -> str:
        return "n_hri_per_subset" if split == "hri" else f"n_{split}"

    @classmethod
    def field_splits(cls) -> dict[str, str]:
        """field -> the one split it shapes (its size and SPLIT_ONLY_KNOBS); the other fields shape all."""
        return {k: split for split in SPLITS for k in (cls.size_field(split), *SPLIT_ONLY_KNOBS.get(split, ()))}

    @classmethod
    def small(cls, **overrides) -> WorldConfig:
        """A few dozen examples per split, for tests."""
        kw = dict(n_train=60, n_val=12, n_test=12, n_unlabeled=12, n_hri_per_subset=4, n_refer=12)
        kw.update(overrides)
        return cls(**kw)

    def replace(self, **kw) -> WorldConfig:
        return dataclasses.replace(self, **kw)
