"""The one place that builds encoder inputs and decoder targets for every task.

Encoder text, TiO style (lowercased by the tokenizer):

    #instruction: <instruction>
    #context: "human: <request> agent: <q1> human: <a1> ..."
    #region: <bin_x0><bin_y0><bin_x1><bin_y1>          (Oracle tasks only)

The human (initial request and answers) and the agent (questions) keep their speaker names in every
role; the instruction alone selects the role. Instructions are the paper's.

| task            | context                                   | region | decoder target        |
|-----------------|-------------------------------------------|--------|-----------------------|
| QUESTIONER      | request + k turns                         |        | question k+1          |
| GUESSER         | request + all turns                       |        | 4 location tokens     |
| ORACLE_ANSWER   | request + k turns + agent's question k+1  | target | answer k+1            |
| ORACLE_REQUEST  | (empty)                                   | target | the initial request   |
| CAPTION         | (none)                                    |        | caption               |
| STOP            | request + k turns                         |        | "yes" iff k == all    |
| DETECTION       | (none)                                    |        | label + 4 bins each, x0 order |

Truncation of long dialogues drops the OLDEST question/answer turns first, then the request, and as a
last resort keeps only the tail of the newest utterance; the instruction header and the region are
never cut. The encoder sequence is `<s> header utterances... closing region </s>`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from sinvig_jax import tokenizer as tk
from sinvig_jax.tasks import AGENT, HUMAN, INSTRUCTIONS, Task, template_sentences  # noqa: F401 (re-exported)

NO_CONTEXT_TASKS = (Task.CAPTION, Task.DETECTION)  # image only: no #context line
ORACLE_TASKS = (Task.ORACLE_ANSWER, Task.ORACLE_REQUEST)


class PromptError(ValueError):
    """Inputs a prompt cannot be built from (empty text, missing region, ...)."""


@dataclasses.dataclass(frozen=True)
class Prompt:
    task: Task
    utterances: tuple[tuple[str, str], ...]  # (speaker, text), oldest first
    region_bins: tuple[int, ...] | None = None

    @property
    def header(self) -> str:
        return f"#instruction: {INSTRUCTIONS[self.task]}"

    def text(self) -> str:
        """The full, untruncated encoder text (for logs and people)."""
        s = self.header
        if self.task not in NO_CONTEXT_TASKS:
            s += '\n#context: "' + " ".join(f"{sp}: {u}" for sp, u in self.utterances) + '"'
        if self.region_bins is not None:
            s += "\n#region: " + tk.bins_text(self.region_bins)
        return s


def _clean(text: str, what: str) -> str:
    t = " ".join(str(text).split())
    if not t:
        raise PromptError(f"empty {what}")
    return t


def build_prompt(task: Task | str, *, request: str = "", turns: Sequence[tuple[str, str]] = (),
                 question: str | None = None, region_bins: Sequence[int] | None = None) -> Prompt:
    """The prompt of `task` for a dialogue state.

    `turns` are the (question, answer) pairs so far; `question` is the agent's pending question that
    the Oracle must answer (ORACLE_ANSWER only); `region_bins` the target's 4 bins (Oracle tasks).
    """
    task = Task(task)
    utts: list[tuple[str, str]] = []
    if task in (Task.QUESTIONER, Task.GUESSER, Task.STOP, Task.ORACLE_ANSWER):
        utts.append((HUMAN, _clean(request, "initial request")))
        for k, (q, a) in enumerate(turns):
            utts.append((AGENT, _clean(q, f"question of turn {k}")))
            utts.append((HUMAN, _clean(a, f"answer of turn {k}")))
    if task == Task.ORACLE_ANSWER:
        if question is None:
            raise PromptError("ORACLE_ANSWER needs the agent's question to answer")
        utts.append((AGENT, _clean(question, "question to answer")))
    elif question is not None:
        raise PromptError(f"{task.value} takes no pending question")
    if task in ORACLE_TASKS:
        if region_bins is None:
            raise PromptError(f"{task.value} needs the target region")
        bins = tuple(int(b) for b in region_bins)
        if len(bins) != 4 or not all(0 <= b < tk.NUM_BINS for b in bins):
            raise PromptError(f"region must be 4 bins in [0, {tk.NUM_BINS}), got {bins}")
    elif region_bins is not None:
        raise PromptError(f"{task.value} takes no region")
    else:
        bins = None
    return Prompt(task, tuple(utts), bins)


def encode_prompt(tok: tk.Tokenizer, prompt: Prompt, max_len: int) -> np.ndarray:
    """Encoder token ids (int32, unpadded, <= max_len), truncating the oldest turns first."""
    head = [tk.BOS_ID] + tok.encode(prompt.header)
    tail: list[int] = []
    if prompt.task not in NO_CONTEXT_TASKS:
        head += tok.encode('\n#context: "')
        tail += tok.encode('"')  # the context's closing quote
    if prompt.region_bins is not None:
        tail += tok.encode("\n#region: ") + [b + tk.BIN_OFFSET for b in prompt.region_bins]
    tail.append(tk.EOS_ID)
    budget = max_len - len(head) - len(tail)
    if budget < 1:
        raise PromptError(f"max_enc_len {max_len} cannot hold the {prompt.task.value} header and region "
                          f"({len(head) + len(tail)} tokens)")
    pieces = [tok.encode(f"{sp}: {u}") for sp, u in prompt.utterances]
    # Drop the oldest Q/A turn (agent question + human answer after the request) while too long.
    has_request = prompt.task in (Task.QUESTIONER, Task.GUESSER, Task.STOP, Task.ORACLE_ANSWER)
    first_turn = 1 if has_request else 0
    while sum(map(len, pieces)) > budget and len(pieces) - first_turn >= 3:
        del pieces[first_turn:first_turn + 2]
    if sum(map(len, pieces)) > budget and has_request and len(pieces) > 1:
        del pieces[0]  # the request goes only when the newest turn alone no longer fits beside it
    body = [i for p in pieces for i in p]
    if len(body) > budget:
        body = body[-budget:]  # newest utterance, tail kept
    return np.asarray(head + body + tail, np.int32)


def speaker_markers(tok: tk.Tokenizer) -> tuple[tuple[int, ...], ...]:
    """The token ids of "human:" and "agent:" as `encode_prompt` writes them at the start of every
    utterance (each utterance is encoded on its own, so its marker always tokenizes the same way):
    what `model.turn_markers` holds for `model.reply_embed`."""
    return tuple(tuple(tok.encode(f"{sp}:")) for sp in (HUMAN, AGENT))


def detection_target(labels: Sequence[str], bins: np.ndarray) -> list[tuple[str, tuple[int, ...]]]:
    """DETECTION target: (label, 4 bins) per object, ordered left to right (x0, then y0)."""
    bins = np.asarray(bins, np.int64).reshape(-1, 4)
    if len(labels) != len(bins) or not len(bins):
        raise PromptError(f"detection needs one label per box, got {len(labels)} labels for {len(bins)} boxes")
    order = sorted(range(len(bins)), key=lambda i: (int(bins[i, 0]), int(bins[i, 1]), i))
    return [(_clean(labels[i], f"label of box {i}"), tuple(int(b) for b in bins[i])) for i in order]


def encode_target(tok: tk.Tokenizer, task: Task | str, target, max_len: int) -> np.ndarray:
    """Decoder ids `<s> target </s>` (int32, <= max_len). For the GUESSER, target is the 4 bins; for
    DETECTION the `detection_target` list, cut after the last object that fits whole."""
    task = Task(task)
    if task == Task.DETECTION:
        body: list[int] = []
        for label, bins in target:
            obj = tok.encode(label) + [int(b) + tk.BIN_OFFSET for b in bins]
            if len(body) + len(obj) > max_len - 2:
                break
            body += obj
        if not body:
            raise PromptError(f"max_dec_len {max_len} cannot hold one detection object")
        return np.asarray([tk.BOS_ID] + body + [tk.EOS_ID], np.int32)
    if task == Task.GUESSER:
        bins = [int(b) for b in target]
        if len(bins) != 4:
            raise PromptError(f"guesser target must be 4 bins, got {bins}")
        body = [b + tk.BIN_OFFSET for b in bins]
    else:
        body = tok.encode(_clean(target, f"{task.value} target"))
    if max_len < 3 or (task == Task.GUESSER and max_len < 6):
        raise PromptError(f"max_dec_len {max_len} is too short for a {task.value} target")
    body = body[: max_len - 2]  # an overlong utterance is cut, but always ends with EOS
    return np.asarray([tk.BOS_ID] + body + [tk.EOS_ID], np.int32)


def stop_target(num_turns: int, total_turns: int) -> str:
    """'yes' (it is clear: ground now) on the full dialogue, 'no' on any shorter prefix."""
    return "yes" if num_turns >= total_turns else "no"


def bucket(n: int, sizes: Sequence[int]) -> int:
    """The smallest of the ascending `sizes` >= n (padded lengths and batch sizes of jitted calls)."""
    for s in sizes:
        if s >= n:
            return s
    raise ValueError(f"{n} exceeds the largest bucket {sizes[-1]}")
