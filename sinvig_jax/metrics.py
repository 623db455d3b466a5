"""Metrics for the InViG benchmark protocol (see REFERENCE.md, "Evaluation").

Four families, all pure functions over host data (numpy / Python), so evaluators stay small:

* Text (MT-VQG / MT-VQA): BLEU-1, BLEU-4, ROUGE-L, METEOR, CIDEr, SPICE with the standard COCO
  caption code (pycocoevalcap) after its Stanford PTB tokenisation.  Needs a Java runtime; SPICE
  additionally needs the Stanford CoreNLP 3.6.0 jars, and is reported as unavailable (with the
  reason) when they are missing -- never as a made-up number.
* Multi-choice retrieval: R@1, R@5, mean rank of the true utterance among VisDial-style candidates.
* Grounding (MT-VG / IVG): box IoU and success = IoU > 0.5 (`sinvig_jax.boxes`, re-exported here).
* Aggregation: success rates and the paper-style markdown benchmark table.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import shutil
import string
import subprocess
import sys
import tempfile
from collections.abc import Hashable, Mapping, Sequence
from typing import Any, Literal

import numpy as np

from sinvig_jax.boxes import box_iou, grounding_success, mean_iou  # noqa: F401 (grounding: re-exported)

# --------------------------------------------------------------------------------------------------
# Text metrics (pycocoevalcap).
# --------------------------------------------------------------------------------------------------

TEXT_METRICS = ("BLEU-1", "BLEU-4", "ROUGE-L", "METEOR", "CIDEr", "SPICE")

# SPICE's jar lists these in its manifest Class-Path (relative to spice/lib); pycocoevalcap would
# try to download them (stanford-corenlp-full-2015-12-09.zip) on first use, which fails offline.
SPICE_CORENLP_JARS = ("stanford-corenlp-3.6.0.jar", "stanford-corenlp-3.6.0-models.jar")

_JAVA_HINT = (
    "pycocoevalcap's PTBTokenizer, METEOR and SPICE run Java: put `java` (>= 8) on PATH, "
    "e.g. `apt-get install default-jre-headless` on Debian/Ubuntu"
)


class JavaNotFoundError(RuntimeError):
    """Raised when the text metrics are asked for but no `java` executable is on PATH."""


def pycocoevalcap_dir() -> str:
    """Directory of the installed pycocoevalcap package (it has no __init__.py, so no __file__)."""
    import pycocoevalcap.bleu.bleu as bleu_module

    return os.path.dirname(os.path.dirname(os.path.abspath(bleu_module.__file__)))


def _spice_lib_dir() -> str:
    return os.path.join(pycocoevalcap_dir(), "spice", "lib")


def _require_java() -> str:
    java = shutil.which("java")
    if java is None:
        raise JavaNotFoundError(f"no `java` executable found on PATH. {_JAVA_HINT}")
    return java


def spice_unavailable_reason() -> str | None:
    """Why SPICE cannot run here (missing java or CoreNLP jars), or None when it can."""
    if shutil.which("java") is None:
        return f"no `java` on PATH. {_JAVA_HINT}"
    lib = _spice_lib_dir()
    missing = [j for j in SPICE_CORENLP_JARS if not os.path.isfile(os.path.join(lib, j))]
    if missing:
        return (
            f"Stanford CoreNLP 3.6.0 jars missing from {lib}: {', '.join(missing)} "
            "(copy them from stanford-corenlp-full-2015-12-09.zip; pycocoevalcap would download "
            "them at first use, which needs internet)"
        )
    return None


@dataclasses.dataclass(frozen=True)
class TextMetrics:
    """Corpus-level caption metrics on the COCO scale (fractions in [0, 1]; CIDEr(-D) in [0, 10]).

    Attributes:
      scores: metric name -> corpus score, only for metrics that were computed.
      unavailable: metric name -> human-readable reason it was not computed (e.g. SPICE offline).
      ids: the prediction ids, in the order of `per_item`.
      per_item: metric name -> [num_items] per-item scores (BLEU-n here is sentence-level BLEU,
        whereas `scores` holds the standard corpus-level BLEU, which is not their mean).
    """

    scores: dict[str, float]
    unavailable: dict[str, str]
    ids: tuple[Hashable, ...]
    per_item: dict[str, np.ndarray]

    def get(self, name: str) -> float | None:
        """The corpus score of `name`, None if it was unavailable or not requested."""
        return self.scores.get(name)

    def as_dict(self) -> dict[str, float | None]:
        """Every requested metric -> score, None where unavailable."""
        names = [m for m in TEXT_METRICS if m in self.scores or m in self.unavailable]
        return {m: self.scores.get(m) for m in names}


def ptb_tokenize(texts: Sequence[str]) -> list[str]:
    """COCO-caption tokenisation: Stanford PTBTokenizer (lower-cased), punctuation tokens dropped.

    Same jar, flags and punctuation list as `pycocoevalcap.tokenizer.ptbtokenizer.PTBTokenizer`,
    but run on a private temp file (not inside site-packages) and with every Unicode line break
    folded to a space first: the Java tokenizer also splits lines at \\v, \\f, U+2028..., which in
    pycocoevalcap silently shifts all later sentences onto the wrong ids.
    """
    from pycocoevalcap.tokenizer import ptbtokenizer

    java = _require_java()
    if not texts:
        return []
    jar = os.path.join(os.path.dirname(ptbtokenizer.__file__), ptbtokenizer.STANFORD_CORENLP_3_4_1_JAR)
    lines = [" ".join(str(t).splitlines()) for t in texts]
    with tempfile.TemporaryDirectory(prefix="sinvig_ptb_") as tmp:
        path = os.path.join(tmp, "sentences.txt")
        with open(path, "w", encoding="utf-8") as f:
            f.write("".join(line + "\n" for line in lines))
        proc = subprocess.run(
            [java, "-cp", jar, "edu.stanford.nlp.process.PTBTokenizer", "-preserveLines", "-lowerCase", path],
            capture_output=True,
            check=False,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"PTBTokenizer failed ({proc.returncode}): {proc.stderr.decode(errors='replace')[-2000:]}")
    out = proc.stdout.decode("utf-8").split("\n")
    if len(out) < len(lines) or any(out[len(lines) :]):
        raise RuntimeError(f"PTBTokenizer returned {len(out)} lines for {len(lines)} sentences")
    punct = set(ptbtokenizer.PUNCTUATIONS)
    return [" ".join(w for w in line.rstrip().split(" ") if w not in punct) for line in out[: len(lines)]]


def _make_meteor():
    """pycocoevalcap's Meteor with stderr to a file (an unread PIPE can fill up and hang java)."""
    from pycocoevalcap.meteor import meteor as meteor_module

    class _Meteor(meteor_module.Meteor):
        def __init__(self):  # noqa: D401 -- same command line as pycocoevalcap, see its __init__.
            import threading

            self._stderr = tempfile.TemporaryFile()
            self.meteor_cmd = [
                _require_java(),
                "-jar",
                "-Xmx2G",
                meteor_module.METEOR_JAR,
                "-",
                "-",
                "-stdio",
                "-l",
                "en",
                "-norm",
            ]
            self.meteor_p = subprocess.Popen(
                self.meteor_cmd,
                cwd=os.path.dirname(os.path.abspath(meteor_module.__file__)),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
            )
            self.lock = threading.Lock()

        def stderr_tail(self) -> str:
            self._stderr.seek(0)
            return self._stderr.read().decode(errors="replace")[-2000:]

        def close(self):
            p = getattr(self, "meteor_p", None)
            if p is not None and p.returncode is None:
                for stream in (p.stdin, p.stdout):
                    try:
                        stream.close()
                    except OSError:
                        pass
                p.kill()
                p.wait()
            if hasattr(self, "_stderr"):
                self._stderr.close()

        def __del__(self):
            self.close()

    return _Meteor()


def _meteor(gts: dict[int, list[str]], res: dict[int, list[str]]) -> tuple[float, np.ndarray]:
    # '|||' is METEOR's field separator on stdin; pycocoevalcap strips it from hypotheses only.
    gts = {k: [r.replace("|||", " ") for r in v] for k, v in gts.items()}
    res = {k: [h.replace("|||", " ") for h in v] for k, v in res.items()}
    scorer = _make_meteor()
    try:
        score, scores = scorer.compute_score(gts, res)
    except (ValueError, OSError) as e:  # java died: empty line instead of a float, or broken pipe
        raise RuntimeError(f"METEOR java process failed: {e}; stderr: {scorer.stderr_tail()}") from e
    finally:
        scorer.close()  # deterministic: never leave the JVM to the garbage collector
    return float(score), np.asarray(scores, dtype=np.float64)


def _spice(gts: dict[int, list[str]], res: dict[int, list[str]]) -> tuple[float, np.ndarray]:
    """SPICE as in pycocoevalcap's Spice.compute_score, without its download, cache or cwd temp files."""
    from pycocoevalcap.spice import spice as spice_module

    spice_dir = os.path.dirname(os.path.abspath(spice_module.__file__))
    items = [{"image_id": k, "test": res[k][0], "refs": gts[k]} for k in sorted(gts)]
    with tempfile.TemporaryDirectory(prefix="sinvig_spice_") as tmp:
        in_path, out_path = os.path.join(tmp, "in.json"), os.path.join(tmp, "out.json")
        with open(in_path, "w", encoding="utf-8") as f:
            json.dump(items, f)
        cmd = [
            _require_java(),
            "-jar",
            "-Xmx8G",
            spice_module.SPICE_JAR,
            in_path,
            "-out",
            out_path,
            "-subset",
            "-silent",
        ]
        proc = subprocess.run(cmd, cwd=spice_dir, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"SPICE java exited {proc.returncode}: {proc.stderr.decode(errors='replace')[-1000:]}")
        with open(out_path, encoding="utf-8") as f:
            results = json.load(f)
    by_id = {r["image_id"]: r["scores"]["All"]["f"] for r in results}
    per_item = np.array([float(by_id[k]) if by_id[k] is not None else np.nan for k in sorted(gts)])
    return float(np.mean(per_item)), per_item


def text_metrics(
    predictions: Mapping[Hashable, str],
    references: Mapping[Hashable, Sequence[str]],
    metrics: Sequence[str] = TEXT_METRICS,
) -> TextMetrics:
    """COCO-caption metrics of generated utterances against human references.

    Args:
      predictions: id -> one generated utterance.
      references: id -> human utterances for the same id; must have exactly the ids of
        `predictions`.  Blank references are ignored; an id with no non-blank reference is an error.
      metrics: subset of TEXT_METRICS to compute.

    Both sides are PTB-tokenised first (lower-case, punctuation removed), exactly like
    pycocoevalcap's COCOEvalCap, then scored by pycocoevalcap's Bleu(4) (corpus level, "closest"
    reference length), Rouge (ROUGE-L, beta 1.2), Meteor 1.5, Cider (CIDEr-D, sigma 6; its idf
    comes from the references of this call, so score a whole split at once, never one item) and
    SPICE 1.0.  SPICE is listed in `unavailable` with the reason when CoreNLP or java is missing or
    the SPICE run fails.

    Raises:
      JavaNotFoundError: no `java` on PATH (tokenisation needs it).
      ValueError: mismatched ids, unknown metric names, or empty references.
    """
    unknown = set(metrics) - set(TEXT_METRICS)
    if unknown:
        raise ValueError(f"unknown text metrics {sorted(unknown)}; known: {TEXT_METRICS}")
    if set(predictions) != set(references):
        missing, extra = set(predictions) - set(references), set(references) - set(predictions)
        raise ValueError(
            f"ids differ: {len(missing)} predictions lack references, {len(extra)} references lack predictions"
        )
    ids = tuple(predictions)
    if not ids:
        raise ValueError("no predictions to score")
    refs = {}
    for k in ids:
        if isinstance(references[k], str):
            raise ValueError(f"references[{k!r}] must be a list of strings, got a str")
        refs[k] = [r for r in references[k] if str(r).strip()]
        if not refs[k]:
            raise ValueError(f"id {k!r} has no non-blank reference")

    # One tokenizer call for everything; integer keys inside (SPICE sorts and JSON-encodes them).
    flat = [predictions[k] for k in ids] + [r for k in ids for r in refs[k]]
    tok = ptb_tokenize(flat)
    res = {i: [tok[i]] for i in range(len(ids))}
    gts, pos = {}, len(ids)
    for i, k in enumerate(ids):
        gts[i] = tok[pos : pos + len(refs[k])]
        pos += len(refs[k])

    scores: dict[str, float] = {}
    per_item: dict[str, np.ndarray] = {}
    unavailable: dict[str, str] = {}
    if "BLEU-1" in metrics or "BLEU-4" in metrics:
        from pycocoevalcap.bleu.bleu import Bleu

        bleu, bleu_items = Bleu(4).compute_score(gts, res, verbose=0)
        for name, n in (("BLEU-1", 0), ("BLEU-4", 3)):
            if name in metrics:
                scores[name], per_item[name] = float(bleu[n]), np.asarray(bleu_items[n], dtype=np.float64)
    if "ROUGE-L" in metrics:
        from pycocoevalcap.rouge.rouge import Rouge

        score, items = Rouge().compute_score(gts, res)
        scores["ROUGE-L"], per_item["ROUGE-L"] = float(score), np.asarray(items, dtype=np.float64)
    if "CIDEr" in metrics:
        from pycocoevalcap.cider.cider import Cider

        score, items = Cider().compute_score(gts, res)
        scores["CIDEr"], per_item["CIDEr"] = float(score), np.asarray(items, dtype=np.float64)
    if "METEOR" in metrics:
        scores["METEOR"], per_item["METEOR"] = _meteor(gts, res)
    if "SPICE" in metrics:
        reason = spice_unavailable_reason()
        if reason is None:
            try:
                score, items = _spice(gts, res)
                if math.isfinite(score):
                    scores["SPICE"], per_item["SPICE"] = score, items
                else:
                    reason = f"SPICE gave no score for {int(np.isnan(items).sum())} of {len(items)} items"
            except Exception as e:  # noqa: BLE001 -- SPICE is optional: report, never crash.
                reason = f"SPICE failed: {type(e).__name__}: {e}"
        if reason is not None:
            unavailable["SPICE"] = reason
    return TextMetrics(scores=scores, unavailable=unavailable, ids=ids, per_item=per_item)


# --------------------------------------------------------------------------------------------------
# Multi-choice retrieval (VisDial-style candidate lists).
# --------------------------------------------------------------------------------------------------

TiePolicy = Literal["pessimistic", "average", "optimistic"]


def candidate_ranks(scores: np.ndarray, true_index: np.ndarray, ties: TiePolicy = "pessimistic") -> np.ndarray:
    """1-based rank of the true candidate in each row of `scores` (higher score = better).

    rank = 1 + #(candidates scoring strictly higher) + a share of the other candidates with an
    exactly equal score: all of them ("pessimistic", the default: a constant scorer gets the worst
    rank C, never a free R@1), half of them ("average", fractional ranks) or none ("optimistic").
    """
    scores = np.asarray(scores, dtype=np.float64)
    true_index = np.asarray(true_index)
    if scores.ndim != 2 or true_index.shape != scores.shape[:1]:
        raise ValueError(f"want scores [N, C] and true_index [N], got {scores.shape} and {true_index.shape}")
    if np.isnan(scores).any():
        raise ValueError("scores contain NaN")
    if true_index.size and (true_index.min() < 0 or true_index.max() >= scores.shape[1]):
        raise ValueError("true_index out of range")
    true = np.take_along_axis(scores, true_index[:, None].astype(np.int64), axis=1)
    higher = (scores > true).sum(axis=1)
    equal_others = (scores == true).sum(axis=1) - 1
    share = {"pessimistic": 1.0, "average": 0.5, "optimistic": 0.0}
    if ties not in share:
        raise ValueError(f"ties must be one of {sorted(share)}, got {ties!r}")
    return 1.0 + higher + share[ties] * equal_others


def retrieval_metrics(scores: np.ndarray, true_index: np.ndarray, ties: TiePolicy = "pessimistic") -> dict[str, float]:
    """R@1, R@5 (fractions), mean rank and MRR of the true candidate; see `candidate_ranks`.

    Args:
      scores: [N, C] candidate scores, higher = more likely (e.g. `length_normalised_logprob`).
      true_index: [N] column of the true candidate in each row.
    """
    ranks = candidate_ranks(scores, true_index, ties)
    if ranks.size == 0:
        raise ValueError("no rows to score")
    return {
        "r1": float(np.mean(ranks <= 1)),
        "r5": float(np.mean(ranks <= 5)),
        "mean_rank": float(np.mean(ranks)),
        "mrr": float(np.mean(1.0 / ranks)),
    }


def _candidate_key(text: str) -> str:
    """Identity used for dedup / 'equal to the truth': case, spacing and edge punctuation ignored."""
    return " ".join(text.lower().split()).strip(string.punctuation + " ")


def sample_candidates(
    true_texts: Sequence[str],
    pool: Sequence[str],
    num_candidates: int = 100,
    seed: int = 0,
    *,
    true_groups: Sequence[Hashable] | None = None,
    pool_groups: Sequence[Hashable] | None = None,
) -> tuple[list[list[str]], np.ndarray]:
    """VisDial-style candidate lists: each truth plus random distractor utterances from the split.

    Candidate set (to be quoted with results):
    * Distractors are drawn uniformly without replacement from the *distinct* utterances of
      `pool` (normally every question -- or every answer -- of the evaluated split). Two texts are
      the same utterance when they agree after lower-casing, collapsing whitespace and stripping
      leading/trailing punctuation ("Yes." == "yes"); the first spelling seen in `pool` is used.
      Blank utterances are never candidates.
    * A distractor never equals its truth (same identity), and with `true_groups`/`pool_groups`
      (e.g. dialogue ids) no utterance said anywhere in the query's own dialogue is used, so all
      distractors come from other dialogues.
    * Every list has the same length C = min(num_candidates, 1 + the fewest distractors available
      to any query); with the default 100 (as VisDial) C is 100 unless the pool has fewer than ~100
      distinct utterances, in which case every list uses all that is available.
    * The truth is put at a uniformly random position (returned as `true_index`), so a scorer
      biased to a position gains nothing.
    * Reproducible: query i uses `np.random.default_rng([seed, i])`, so its list depends only on
      (seed, i, its truth/group, the pool) -- evaluating the first M queries gives the same lists.

    Returns:
      candidates: N lists of C strings; true_index: [N] int64 position of the truth in each list.
    """
    if num_candidates < 2:
        raise ValueError(f"num_candidates must be >= 2, got {num_candidates}")
    if (true_groups is None) != (pool_groups is None):
        raise ValueError("give both true_groups and pool_groups, or neither")
    if true_groups is not None and (len(true_groups) != len(true_texts) or len(pool_groups) != len(pool)):
        raise ValueError("true_groups / pool_groups must align with true_texts / pool")

    key_index: dict[str, int] = {}
    surface: list[str] = []
    group_keys: dict[Hashable, set[int]] = collections.defaultdict(set)
    for j, text in enumerate(pool):
        key = _candidate_key(text)
        if not key:
            continue
        if key not in key_index:
            key_index[key] = len(surface)
            surface.append(text)
        if pool_groups is not None:
            group_keys[pool_groups[j]].add(key_index[key])

    excluded: list[set[int]] = []
    for i, text in enumerate(true_texts):
        ex = set(group_keys.get(true_groups[i], ())) if true_groups is not None else set()
        if _candidate_key(text) in key_index:
            ex.add(key_index[_candidate_key(text)])
        excluded.append(ex)
    num_keys = len(surface)
    fewest = min((num_keys - len(ex) for ex in excluded), default=num_keys)
    size = min(num_candidates, 1 + fewest)
    if size < 2:
        raise ValueError(f"pool too small: some query has no eligible distractor ({num_keys} distinct utterances)")

    candidates, true_index = [], np.zeros(len(true_texts), dtype=np.int64)
    for i, text in enumerate(true_texts):
        rng = np.random.default_rng([seed, i])
        # Over-draw by the number of excluded utterances, so enough survive the filter.
        draw = rng.choice(num_keys, size=min(num_keys, size - 1 + len(excluded[i])), replace=False)
        picks = [surface[j] for j in draw if j not in excluded[i]][: size - 1]
        true_index[i] = rng.integers(size)
        picks.insert(int(true_index[i]), text)
        candidates.append(picks)
    return candidates, true_index


def length_normalised_logprob(token_logprobs: Any, mask: Any) -> Any:
    """Mean log-probability over the valid tokens of each candidate: [N, T], [N, T] -> [N].

    Works on numpy arrays (returns numpy) and on jax arrays, also inside `jax.jit` (returns jax).
    Masked positions are ignored even when they hold -inf/NaN; a candidate with no valid token
    scores -inf, i.e. it is never preferred.
    """
    xp = np
    jax = sys.modules.get("jax")
    if jax is not None and isinstance(token_logprobs, jax.Array):
        xp = jax.numpy
    else:
        token_logprobs = np.asarray(token_logprobs, dtype=np.float64)
    mask = xp.asarray(mask).astype(bool)
    total = xp.where(mask, token_logprobs, 0.0).sum(axis=-1)
    count = mask.sum(axis=-1)
    return xp.where(count > 0, total / xp.maximum(count, 1), -xp.inf)


# --------------------------------------------------------------------------------------------------
# Aggregation and reporting.
# --------------------------------------------------------------------------------------------------


def success_rate(successes: Sequence[bool] | np.ndarray) -> tuple[float | None, int]:
    """(fraction of True, count); the rate is None for an empty input (printed as 'n/a')."""
    arr = np.asarray(successes, dtype=bool).reshape(-1)
    return (float(arr.mean()) if arr.size else None), int(arr.size)


_TEXT_COLUMNS = ("B1", "B4", "R-L", "METEOR", "CIDEr", "SPICE", "R@1", "R@5", "MeanRank")

# The paper's detailed table: grouped headers, then their sub-columns. Row keys are "GROUP/COLUMN".
BENCHMARK_COLUMNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("MT-VQG", _TEXT_COLUMNS),
    ("MT-VQA", _TEXT_COLUMNS),
    ("MT-VG", ("SR",)),
    ("IVG", ("SR", "turns")),
)

_TEXT_TO_COLUMN = {
    "BLEU-1": "B1",
    "BLEU-4": "B4",
    "ROUGE-L": "R-L",
    "METEOR": "METEOR",
    "CIDEr": "CIDEr",
    "SPICE": "SPICE",
}


def benchmark_row(
    model: str,
    *,
    vqg_text: TextMetrics | None = None,
    vqg_retrieval: Mapping[str, float] | None = None,
    vqa_text: TextMetrics | None = None,
    vqa_retrieval: Mapping[str, float] | None = None,
    vg_success: float | None = None,
    ivg_success: float | None = None,
    ivg_turns: float | None = None,
) -> dict[str, Any]:
    """One row for `format_benchmark_table`, in display units.

    Text metrics, R@k and success rates are shown x100 (CIDEr too, the usual COCO convention);
    mean rank and mean number of turns as they are. Anything missing stays absent ('n/a').
    """
    row: dict[str, Any] = {"model": model}
    for group, text, retrieval in (("MT-VQG", vqg_text, vqg_retrieval), ("MT-VQA", vqa_text, vqa_retrieval)):
        if text is not None:
            for name, value in text.scores.items():
                row[f"{group}/{_TEXT_TO_COLUMN[name]}"] = 100.0 * value
        if retrieval is not None:
            row[f"{group}/R@1"] = 100.0 * retrieval["r1"]
            row[f"{group}/R@5"] = 100.0 * retrieval["r5"]
            row[f"{group}/MeanRank"] = retrieval["mean_rank"]
    for key, value, scale in (
        ("MT-VG/SR", vg_success, 100.0),
        ("IVG/SR", ivg_success, 100.0),
        ("IVG/turns", ivg_turns, 1.0),
    ):
        if value is not None:
            row[key] = scale * value
    return row


def _format_cell(value: Any, digits: int) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.{digits}f}"
    return str(value)


def format_benchmark_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[tuple[str, Sequence[str]]] = BENCHMARK_COLUMNS,
    *,
    digits: int = 1,
    name_key: str = "model",
) -> str:
    """Markdown table laid out like the paper's detailed results (grouped headers).

    Markdown has no column spans, so the markdown header row carries the group names (each over
    its first sub-column), and the first body row the bold sub-column names. Each row is a mapping
    with `name_key` and "GROUP/COLUMN" keys (see `benchmark_row`); missing, None or NaN -> 'n/a'.
    Floats print with `digits` decimals.
    """
    keys = [f"{group}/{col}" for group, cols in columns for col in cols]
    known = set(keys) | {name_key}
    for row in rows:
        unknown = set(row) - known
        if unknown:
            raise ValueError(f"row {row.get(name_key)!r} has keys not in the table: {sorted(unknown)}")
    groups = [""] + [group if i == 0 else "" for group, cols in columns for i in range(len(cols))]
    subs = ["**Model**"] + [f"**{col}**" for _, cols in columns for col in cols]
    lines = [
        "| " + " | ".join(groups) + " |",
        "|" + "|".join([":---"] + [":---:"] * len(keys)) + "|",
        "| " + " | ".join(subs) + " |",
    ]
    for row in rows:
        cells = [str(row.get(name_key, ""))] + [_format_cell(row.get(k), digits) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
