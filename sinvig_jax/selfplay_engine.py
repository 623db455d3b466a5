"""Batched self-play: N interactive-grounding games at once, every role's model call batched.

    engine = SelfPlayEngine(questioner=agent)                      # one model plays every role
    engine = SelfPlayEngine(questioner=r0, guesser=r0, oracle=r2)   # cross-validation (paper Table 3)
    results = engine.play(games)                                    # games: list[GameSpec]
    results = engine.play(games, answer_fn=fn)                      # external answerer (simulated users)

A game: the Oracle states the request for the target (unless the GameSpec gives one); then, before
every question, i.e. after the request and after each answer, the stop predictor is consulted
(the paper consults it after each answer, TiO before each turn; checking after the request too
lets an unambiguous request be grounded at once, and matches `Agent.step`; `stop_before_first=False`
gives the paper's variant). Not clear and fewer than `max_turns` questions: the Questioner asks and the
Oracle (or `answer_fn`) answers. Otherwise the game ends ('predictor', or 'cap' when the predictor
is still unsure after `max_turns` answers) and, once all games ended, the Guesser grounds every game
in one batched call.

Batching: each turn makes one batched call per role (stop, ask, answer) over the games still running,
however many there are; the agents split a call into chunks of `max_batch` rows, pad each chunk to a
power-of-two bucket and its encoder text to a length bucket, so jit compiles a bounded set of shapes.
No Python loop runs per game around a model call (the per-game work is prompt building and
tokenisation). The image half of the encoder (ResNet) runs once per image and model (games given the same
PreparedImage object share it): each agent's
`image_features` of all games are computed at its first call and stay on the device, and every later
call passes the rows of the games still running (`ImageFeatures.take`), so a turn re-encodes only text.
They are held for the whole `play` call (sinvig_huge: 32x32x1024 bfloat16, 2 MiB per game and model), so
play long game lists in slices of a few hundred games.

`answer_fn(game_indices, questions) -> answers`: indices into the `games` list given to `play`, one
question per index; it must return one answer per question (e.g. a tabletop SimulatedUser per game:
`answerer_from_users(users)`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sinvig_jax import tokenizer as tk
from sinvig_jax.agent import EMPTY_UTTERANCE, Agent, AgentInputError, ImageLike, PreparedImage, prepare_image
from sinvig_jax.boxes import box_iou
from sinvig_jax.inference import ImageFeatures

AnswerFn = Callable[[list[int], list[str]], Sequence[str]]
SUCCESS_IOU = 0.5  # InViG success: IoU strictly above 0.5 (also the self-evolution keep rule)


@dataclasses.dataclass
class GameSpec:
    """One game to play: the image, the target (pixel xyxy of the original image) and, optionally, the
    initial request (else the Oracle states it). image_id / target_index are carried to the result."""

    image: ImageLike
    target_box: Sequence[float]
    request: str | None = None
    image_id: str = ""
    target_index: int = -1


@dataclasses.dataclass
class GameResult:
    image_id: str
    target_index: int
    width: int
    height: int
    target_box: np.ndarray  # float32 [4] pixel xyxy
    request: str
    request_from: str  # 'given' | 'oracle'
    turns: list[tuple[str, str]]
    stop_probs: list[float]  # p_yes at each consultation, in order
    num_turns: int
    stopped_by: str  # 'predictor' | 'cap'
    box: np.ndarray  # float32 [4] final Guesser box, pixel xyxy
    iou: float

    @property
    def success(self) -> bool:
        return self.iou > SUCCESS_IOU

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(target_box=self.target_box.tolist(), box=self.box.tolist(), turns=[list(t) for t in self.turns],
                 success=self.success)
        return d


def answerer_from_users(users: Sequence[Any]) -> AnswerFn:
    """answer_fn over one user object per game, each with `.answer(question) -> str`."""
    return lambda idx, questions: [users[i].answer(q) for i, q in zip(idx, questions, strict=True)]


def games_from_records(records: Sequence[Any], *, rng: np.random.Generator | int | None = None,
                       use_requests: bool = True) -> list[GameSpec]:
    """GameSpecs from `data_pipelines.records.Record`s: the labeled target, or (unlabeled records, the
    self-evolution pool) a random object among the record's boxes; the record's request if it has one
    and `use_requests`, else the Oracle will state one."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    games = []
    for r in records:
        boxes = np.asarray(r.boxes, np.float32).reshape(-1, 4)
        if not len(boxes):
            raise AgentInputError(f"record {r.image_id!r} has no boxes to pick a target from")
        target = int(r.target) if int(r.target) >= 0 else int(rng.integers(len(boxes)))
        games.append(GameSpec(image=r.image, target_box=boxes[target], image_id=r.image_id, target_index=target,
                              request=(r.request or None) if use_requests else None))
    return games


class SelfPlayEngine:
    """Questioner / Guesser / Oracle / stopper, each an `Agent` (possibly from different checkpoints).

    guesser, oracle and stopper default to the questioner's model; max_turns and stop_threshold to the
    questioner's and stopper's decode settings."""

    def __init__(self, questioner: Agent, guesser: Agent | None = None, oracle: Agent | None = None,
                 stopper: Agent | None = None, *, max_turns: int | None = None, stop_threshold: float | None = None,
                 stop_before_first: bool = True):
        self.questioner = questioner
        self.guesser = guesser or questioner
        self.oracle = oracle or questioner
        self.stopper = stopper or questioner
        self.max_turns = int(questioner.max_turns if max_turns is None else max_turns)
        self.stop_threshold = float(self.stopper.stop_threshold if stop_threshold is None else stop_threshold)
        self.stop_before_first = stop_before_first

    def play(self, games: Sequence[GameSpec], *, answer_fn: AnswerFn | None = None) -> list[GameResult]:
        n = len(games)
        if not n:
            return []
        images: list[PreparedImage] = [prepare_image(g.image) for g in games]
        targets = [tk.check_box(g.target_box, im.width, im.height).astype(np.float32)
                   for g, im in zip(games, images, strict=True)]  # BoxError for a target outside its image
        all_feats: dict[int, ImageFeatures] = {}  # id(agent) -> its features of every game's image

        # games on one image (the same PreparedImage, e.g. several targets of a pool image) share its features
        row_of: dict[int, int] = {}
        distinct: list[PreparedImage] = []
        for im in images:
            if id(im) not in row_of:
                row_of[id(im)] = len(distinct)
                distinct.append(im)
        image_row = np.asarray([row_of[id(im)] for im in images], np.int32)  # game -> its row in `distinct`

        def feats(agent: Agent, rows: Sequence[int]) -> ImageFeatures:
            """`agent`'s image features of the games `rows` (each distinct image's computed once, at the
            agent's first call)."""
            if id(agent) not in all_feats:
                all_feats[id(agent)] = agent.image_features(distinct).take(image_row)
            return all_feats[id(agent)].take(rows)

        # -- requests: given, or stated by the Oracle (one batched call) ------------------------------------
        requests = [g.request for g in games]
        missing = [i for i, r in enumerate(requests) if not r]
        if missing:
            stated = self.oracle.request_batch([images[i] for i in missing], [targets[i] for i in missing],
                                               features=feats(self.oracle, missing))
            for i, r in zip(missing, stated, strict=True):
                requests[i] = r
        turns: list[list[tuple[str, str]]] = [[] for _ in range(n)]
        stop_probs: list[list[float]] = [[] for _ in range(n)]
        stopped_by = [""] * n

        # -- turns: stop? -> ask -> answer, batched over the running games ---------------------------------
        running = list(range(n))
        for turn in range(self.max_turns + 1):
            if not running:
                break
            if turn > 0 or self.stop_before_first:
                p = self.stopper.stop_batch([images[i] for i in running], [requests[i] for i in running],
                                            [turns[i] for i in running], features=feats(self.stopper, running))
                still = []
                for i, pi in zip(running, p, strict=True):
                    stop_probs[i].append(float(pi))
                    if pi >= self.stop_threshold:
                        stopped_by[i] = "predictor"
                    else:
                        still.append(i)
                running = still
            if turn == self.max_turns:  # the cap: the rest ground now, whatever the predictor says
                for i in running:
                    stopped_by[i] = "cap"
                break
            if not running:
                break
            def sub(xs, running=running):
                return [xs[i] for i in running]

            questions = self.questioner.ask_batch(sub(images), sub(requests), sub(turns),
                                                  features=feats(self.questioner, running))
            if answer_fn is not None:
                answers = list(answer_fn(list(running), list(questions)))
                if len(answers) != len(running):
                    raise ValueError(f"answer_fn returned {len(answers)} answers for {len(running)} questions")
                answers = [" ".join(str(a).split()) or EMPTY_UTTERANCE for a in answers]
            else:
                answers = self.oracle.answer_batch(sub(images), sub(requests), sub(turns), questions, sub(targets),
                                                   features=feats(self.oracle, running))
            for i, q, a in zip(running, questions, answers, strict=True):
                turns[i].append((q, a))

        # -- the Guesser's final box for every game (one batched call) ----------------------------------
        boxes = self.guesser.ground_batch(images, requests, turns, features=feats(self.guesser, range(n)))
        ious = box_iou(boxes, np.stack(targets))
        return [GameResult(image_id=g.image_id, target_index=int(g.target_index), width=images[i].width,
                           height=images[i].height, target_box=targets[i], request=requests[i],
                           request_from="given" if g.request else "oracle", turns=turns[i],
                           stop_probs=stop_probs[i], num_turns=len(turns[i]), stopped_by=stopped_by[i],
                           box=boxes[i], iou=float(ious[i]))
                for i, g in enumerate(games)]


def summarize(results: Sequence[GameResult]) -> dict[str, float]:
    """Success rate (IoU > 0.5), mean IoU, mean turns and the share of games ended by the predictor."""
    if not results:
        return {"games": 0}
    return {"games": len(results), "success_rate": float(np.mean([r.success for r in results])),
            "mean_iou": float(np.mean([r.iou for r in results])),
            "mean_turns": float(np.mean([r.num_turns for r in results])),
            "stopped_by_predictor": float(np.mean([r.stopped_by == "predictor" for r in results]))}
