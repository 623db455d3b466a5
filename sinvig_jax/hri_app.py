"""`python -m sinvig_jax.hri_app`: the paper's blind human evaluation as a web app (Gradio), on SQLite.

    python -m sinvig_jax.hri_app --checkpoints workdirs/r0 workdirs/r1 workdirs/r2 --db hri.sqlite
    python -m sinvig_jax.hri_app --db hri.sqlite --export results/      # CSV tables + per-model summary

A participant gets an image and a target (the next image of the hri split, the target outlined in
green, its fixed initial request; or an image they upload and a request they type), talks in turn to
three models whose identity is hidden and whose order is shuffled per participant ("Model 1/2/3"):
each model asks questions until it answers with a box (drawn in red), the participant may correct a
box (online correction: the model grounds again), then goes on to the next model. Last they rank the
three: best / middle / worst, with the paper's ties (all tied, a tied best + worst, best + a tied
worst) or a strict order.

Storage: every turn (who said what, the box, p_yes, latency), every model's outcome (questions, final
box, IoU with the target, success) and the ranking is written to SQLite in its own transaction (WAL),
so a crash or a reload loses nothing already answered; the task's image is stored with the
participant.

Resuming: after a reload of the page or a restart of the app, entering the same name or participant
code on the first page goes on where that participant stopped (the name is what an operator assigns
and types at the start, so nothing new has to be handed out or copied; the page also shows the
participant's id, which resumes them too, e.g. an anonymous one). `Study.resume` rebuilds the task,
the hidden order, every conversation (turns, boxes, corrections) and the slot they were at (a model's
conversation or the ranking) from the database alone; the agent keeps no state beyond the dialogue,
so its next action is the one an uninterrupted run gives (a reply it owed when the app stopped is
computed then). Only a name's newest participant is resumed: once they have finished, the name
starts a new participant (the page says so). The resuming tab takes the participant over: any other
tab of theirs is refused from its next action on, with a message, so turns never interleave.

`--export DIR` writes participants.csv (with each one's status, finished or unfinished, and resumes),
turns.csv, outcomes.csv (both with the participant's status), rankings.csv and summary.csv /
summary.json: per model, over finished participants only, the mean rank (ties share their places),
pairwise win rates (a tie is half a win), success rate (IoU > 0.5), mean questions and mean latency,
and the unfinished participants' conversations counted apart (summary.json also gives the
participant counts). Offline: Gradio analytics off, no hub calls; loopback by default.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import os
import sqlite3
import sys
import threading
import time
import uuid

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from sinvig_jax import cli  # noqa: E402

LABELS = ("best", "middle", "worst")
SUCCESS_IOU = 0.5
DISPLAY_SIDE = 384  # images are shown at least this large (the tabletop world's are 96 px)

SCHEMA = """
CREATE TABLE IF NOT EXISTS participants (
  id TEXT PRIMARY KEY, name TEXT, created REAL, image_id TEXT, source TEXT, request TEXT,
  target_box TEXT, width INTEGER, height INTEGER, model_order TEXT, finished REAL,
  session TEXT, resumes INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS images (participant_id TEXT PRIMARY KEY, png BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS turns (
  id INTEGER PRIMARY KEY AUTOINCREMENT, participant_id TEXT, model TEXT, slot INTEGER, turn INTEGER,
  speaker TEXT, kind TEXT, text TEXT, box TEXT, p_yes REAL, latency_s REAL, created REAL);
CREATE INDEX IF NOT EXISTS turns_of_participant ON turns (participant_id, id);
CREATE TABLE IF NOT EXISTS outcomes (
  participant_id TEXT, model TEXT, slot INTEGER, questions INTEGER, corrections INTEGER, final_box TEXT,
  iou REAL, success INTEGER, mean_latency_s REAL, created REAL, PRIMARY KEY (participant_id, model));
CREATE TABLE IF NOT EXISTS rankings (
  participant_id TEXT, model TEXT, slot INTEGER, label TEXT, rank REAL, created REAL,
  PRIMARY KEY (participant_id, model));
"""
# participants' columns added since the first schema (`session`: the tab that holds the participant;
# `resumes`: how often they were resumed): an older database gets them when it is opened
ADDED_COLUMNS = {"session": "TEXT", "resumes": "INTEGER NOT NULL DEFAULT 0"}


# --------------------------------------------------------------------------------------------------
# Rankings with ties
# --------------------------------------------------------------------------------------------------
def ranks_of(labels: list[str]) -> list[float]:
    """Fractional ranks (1 = best) of three labels, or ValueError for a pattern the study does not
    allow. Allowed: best/middle/worst once each; two 'best' + 'worst'; 'best' + two 'worst'; all three
    the same (all tied). Tied models share the places they span (two tied best: 1.5 each)."""
    if len(labels) != 3 or any(x not in LABELS for x in labels):
        raise ValueError(f"rank each of the three models best, middle or worst (got {labels})")
    counts = {x: labels.count(x) for x in LABELS}
    if len(set(labels)) == 1:
        return [2.0, 2.0, 2.0]
    if sorted(labels) == sorted(LABELS):
        return [float(LABELS.index(x) + 1) for x in labels]
    if counts["best"] == 2 and counts["worst"] == 1:
        return [1.5 if x == "best" else 3.0 for x in labels]
    if counts["best"] == 1 and counts["worst"] == 2:
        return [1.0 if x == "best" else 2.5 for x in labels]
    raise ValueError("with a tie, use only best and worst (two best + one worst, or one best + two worst), "
                     "or give all three the same label")


def box_iou(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


# --------------------------------------------------------------------------------------------------
# SQLite
# --------------------------------------------------------------------------------------------------
class StudyDB:
    """The study's tables; one connection per thread (Gradio runs handlers in a thread pool). An older
    database gets the columns and tables added since (ADDED_COLUMNS, `images`) when it is opened."""

    def __init__(self, path: str):
        self.path = path
        self._local = threading.local()
        with self.connect() as conn:
            conn.executescript(SCHEMA)
            have = {r[1] for r in conn.execute("PRAGMA table_info(participants)")}
            for column, decl in ADDED_COLUMNS.items():
                if column not in have:
                    conn.execute(f"ALTER TABLE participants ADD COLUMN {column} {decl}")

    def connect(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.row_factory = sqlite3.Row
            self._local.conn = conn
        return conn

    def write(self, sql: str, args=()) -> int:
        """One statement in its own transaction (committed on success, rolled back on error); returns the
        number of rows it changed."""
        with self.connect() as conn:
            return conn.execute(sql, args).rowcount

    def rows(self, sql: str, args=()) -> list[dict]:
        return [dict(r) for r in self.connect().execute(sql, args).fetchall()]


# --------------------------------------------------------------------------------------------------
# The study (no UI): one participant's three conversations and ranking
# --------------------------------------------------------------------------------------------------
ANONYMOUS = "anonymous"  # the name of a participant who gave none: resumed by their code only


class SessionMoved(ValueError):
    """A write from a tab whose participant was since resumed in another tab (or has finished)."""


@dataclasses.dataclass
class Task:
    image: Image.Image
    request: str
    target_box: np.ndarray | None  # pixel xyxy; None for an upload
    image_id: str
    source: str  # 'hri' | 'upload'


@dataclasses.dataclass
class Conversation:
    """One model's conversation, built event by event by `apply`: live, right after each event is
    logged, and on a resume from the logged turns, so a resumed conversation is the one that was left."""

    model: str
    turns: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # the dialogue the agent sees
    question: str | None = None  # the model's pending question
    box: np.ndarray | None = None
    corrections: int = 0
    latencies: list[float] = dataclasses.field(default_factory=list)
    messages: list[dict] = dataclasses.field(default_factory=list)  # the chat as shown
    owed: str | None = None  # the model's reply still due: 'step' (after the request or an answer) or 'correct'

    def apply(self, kind: str, text: str | None = None, box=None, latency_s: float | None = None) -> None:
        """One event of the turns table: the human's request / answer / correction or the model's
        question / box. ValueError for an event that cannot follow the ones before."""
        from sinvig_jax.agent import correction_turns

        if kind in ("request", "answer", "correction"):
            if kind == "request" and self.messages:
                raise ValueError("a second request in one conversation")
            if kind == "answer":
                if self.question is None:
                    raise ValueError("an answer to no question")
                self.turns.append((self.question, text))
            if kind == "correction":
                if self.box is None:
                    raise ValueError("a correction before any box")
                self.turns = list(correction_turns(self.turns, text))
                self.corrections += 1
            self.question, self.owed = None, "correct" if kind == "correction" else "step"
            self.messages.append({"role": "user", "content": text})
        elif kind in ("question", "box"):
            if self.owed is None:
                raise ValueError(f"a model {kind} that nothing asked for")
            self.owed = None
            self.latencies.append(latency_s)
            if kind == "question":
                self.question = text
                self.messages.append({"role": "assistant", "content": text})
            else:
                self.box = np.asarray(box, np.float32)
                coords = ", ".join(f"{v:.0f}" for v in self.box)
                self.messages.append({"role": "assistant", "content": f"This one (the red box: {coords})."})
        else:
            raise ValueError(f"unknown turn kind {kind!r}")


def _clean(text) -> str:
    return " ".join(str(text or "").split())


def _box_json(box) -> str:
    # float32 -> float is exact, so a resumed conversation holds the very box the model gave
    return json.dumps(None if box is None else [float(v) for v in np.asarray(box, np.float32)])


class Study:
    """Agents by (hidden) name, a task source and the database.

    A participant's state (a dict: pid, name, task, order, slot, convs, session) lives in the browser
    tab; the database holds all of it, so `resume` rebuilds it in a new tab or a new process. Every
    write names the tab's `session` and is refused (SessionMoved) once another tab has resumed the
    participant: two tabs never interleave their turns."""

    def __init__(self, agents: dict, db: StudyDB, tasks: list[Task] | None = None, seed: int = 0):
        if len(agents) != 3:
            raise ValueError(f"the study compares three models, got {len(agents)}")
        self.agents, self.db, self.tasks = agents, db, tasks or []
        self.rng = np.random.default_rng(seed)
        self._lock = threading.Lock()  # agents are called one at a time
        self._next_task = 0

    def next_task(self) -> Task:
        if not self.tasks:
            raise ValueError("no study images were loaded (--data): upload an image")
        with self._lock:
            done = {r["image_id"] for r in self.db.rows("SELECT image_id FROM participants WHERE source='hri'")}
            for k in range(len(self.tasks)):
                t = self.tasks[(self._next_task + k) % len(self.tasks)]
                if t.image_id not in done:
                    self._next_task = (self._next_task + k + 1) % len(self.tasks)
                    return t
            t = self.tasks[self._next_task]
            self._next_task = (self._next_task + 1) % len(self.tasks)
            return t

    def begin(self, name: str, task: Task) -> dict:
        """A new participant: the task (its image stored too), the hidden shuffled order and three empty
        conversations."""
        order = list(self.agents)
        self.rng.shuffle(order)
        pid, session, name = uuid.uuid4().hex[:12], uuid.uuid4().hex, _clean(name) or ANONYMOUS
        png = io.BytesIO()
        task.image.save(png, "PNG")
        with self.db.connect() as conn:
            conn.execute("INSERT INTO participants (id, name, created, image_id, source, request, target_box, width, "
                         "height, model_order, session) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                         (pid, name, time.time(), task.image_id, task.source, task.request,
                          json.dumps(None if task.target_box is None else [float(v) for v in task.target_box]),
                          task.image.width, task.image.height, json.dumps(order), session))
            conn.execute("INSERT INTO images VALUES (?,?)", (pid, png.getvalue()))
        return {"pid": pid, "name": name, "task": task, "order": order, "slot": 0,
                "convs": [Conversation(m) for m in order], "session": session}

    # -- resuming -------------------------------------------------------------------------------------
    def find(self, code: str) -> str | None:
        """The participant id `code` resumes: `code` is a participant id, or a name whose newest
        participant (case-insensitive) has not finished; None where it names no such participant
        (a new one starts). ValueError for the id of a finished participant."""
        code = _clean(code)
        if not code:
            return None
        for row in self.db.rows("SELECT id, finished FROM participants WHERE id=?", (code,)):
            if row["finished"] is not None:
                raise ValueError(f"participant {code} has finished the study (ranking submitted): enter a name "
                                 "to start a new participant")
            return code
        if code.lower() == ANONYMOUS:
            return None
        newest = self.db.rows("SELECT id, finished FROM participants WHERE name=? COLLATE NOCASE "
                              "ORDER BY created DESC LIMIT 1", (code,))
        return newest[0]["id"] if newest and newest[0]["finished"] is None else None

    def finished_before(self, name: str) -> int:
        """How many participants of this name (case-insensitive) have finished."""
        return self.db.rows("SELECT COUNT(*) AS n FROM participants WHERE name=? COLLATE NOCASE AND finished "
                            "IS NOT NULL", (_clean(name),))[0]["n"]

    def resume(self, code: str) -> dict | None:
        """The unfinished participant `code` names (see `find`), rebuilt from the database alone and taken
        over by the caller's tab: the task, the hidden order, every conversation as logged and the slot
        they were at (3: the ranking). From now on writes of any earlier tab of theirs are refused. A
        reply the model still owed (its request or answer logged, the model's question or box not) comes
        with the next `open_conversation`: the agent sees only the logged dialogue, so it is the reply
        an uninterrupted run gives. None where `code` names no unfinished participant."""
        pid = self.find(code)
        if pid is None:
            return None
        session = uuid.uuid4().hex
        with self.db.connect() as conn:  # take over and read in one transaction: no old tab's write in between
            if conn.execute("UPDATE participants SET session=?, resumes=resumes+1 WHERE id=? AND finished IS NULL",
                            (session, pid)).rowcount != 1:
                raise ValueError(f"participant {pid} has just finished the study")
            part = dict(conn.execute("SELECT * FROM participants WHERE id=?", (pid,)).fetchone())
            turns = [dict(r) for r in conn.execute("SELECT * FROM turns WHERE participant_id=? ORDER BY id", (pid,))]
            done = [r[0] for r in conn.execute("SELECT slot FROM outcomes WHERE participant_id=? ORDER BY slot",
                                               (pid,))]
            png = conn.execute("SELECT png FROM images WHERE participant_id=?", (pid,)).fetchone()
            return self._rebuild(part, turns, done, None if png is None else png[0], session)  # error: rolled back

    def _rebuild(self, part: dict, turns: list[dict], done: list[int], png: bytes | None, session: str) -> dict:
        pid = part["id"]
        order = json.loads(part["model_order"])
        if sorted(order) != sorted(self.agents):
            raise ValueError(f"participant {pid} ({part['name']}) talked to the models {sorted(order)}, this app "
                             f"has {sorted(self.agents)}: start it with the same --checkpoints to resume them")
        convs = [Conversation(m) for m in order]
        for t in turns:
            where = f"participant {pid}, turn row {t['id']} ({t['kind']})"
            if not (isinstance(t["slot"], int) and 0 <= t["slot"] < 3 and order[t["slot"]] == t["model"]):
                raise ValueError(f"{where}: model {t['model']!r} in slot {t['slot']} is not in their order {order}")
            try:
                convs[t["slot"]].apply(t["kind"], t["text"], json.loads(t["box"]) if t["box"] else None,
                                       t["latency_s"])
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from e
        if done != list(range(len(done))) or any(convs[k].box is None for k in done):
            raise ValueError(f"participant {pid}: outcomes for slots {done} do not match the logged conversations")
        return {"pid": pid, "name": part["name"], "task": self._stored_task(part, png), "order": order,
                "slot": len(done), "convs": convs, "session": session}

    def _stored_task(self, part: dict, png: bytes | None) -> Task:
        if png is not None:
            image = Image.open(io.BytesIO(png))
            image.load()
        else:  # a participant from before the database held images: the study image of that id
            image = next((t.image for t in self.tasks if part["source"] == "hri" and t.image_id == part["image_id"]),
                         None)
            if image is None:
                raise ValueError(f"participant {part['id']}'s image {part['image_id']!r} is neither in the database "
                                 "nor among the study images loaded (--data): they cannot be resumed")
        if image.size != (part["width"], part["height"]):
            raise ValueError(f"participant {part['id']}'s image is {image.width}x{image.height} px, the database "
                             f"says {part['width']}x{part['height']}")
        target = json.loads(part["target_box"])
        return Task(image.convert("RGB"), part["request"], None if target is None else np.asarray(target, np.float32),
                    part["image_id"], part["source"])

    # -- the conversations ----------------------------------------------------------------------------
    def _current(self, st: dict) -> Conversation:
        if st["slot"] >= len(st["convs"]):
            raise ValueError("all three conversations are over: rank the models")
        return st["convs"][st["slot"]]

    def _moved(self, st: dict) -> SessionMoved:
        finished = self.db.rows("SELECT finished FROM participants WHERE id=?", (st["pid"],))
        if finished and finished[0]["finished"] is not None:
            return SessionMoved(f"participant {st['name']} has finished the study: nothing more is saved here")
        return SessionMoved(f"participant {st['name']} was opened again in another tab or window, which goes on "
                            f"from here. To go on in this one instead, reload the page and enter {st['name']!r} "
                            f"(or the code {st['pid']}) again.")

    def _log(self, st: dict, speaker: str, kind: str, text: str | None, box=None, p_yes=None, latency=None):
        """Writes one event if this tab still holds the participant (one statement: atomic), then applies it."""
        conv = self._current(st)
        n = self.db.write("INSERT INTO turns (participant_id, model, slot, turn, speaker, kind, text, box, p_yes, "
                          "latency_s, created) SELECT ?,?,?,?,?,?,?,?,?,?,? WHERE EXISTS (SELECT 1 FROM participants "
                          "WHERE id=? AND session=? AND finished IS NULL)",
                          (st["pid"], conv.model, st["slot"], len(conv.turns), speaker, kind, text, _box_json(box),
                           p_yes, latency, time.time(), st["pid"], st["session"]))
        if n != 1:
            raise self._moved(st)
        conv.apply(kind, text, box, latency)

    def open_conversation(self, st: dict) -> Conversation:
        """The current model hears the request and takes its first action; on a resumed conversation, the
        model gives the reply it still owed (if any)."""
        conv = self._current(st)
        if not conv.messages:
            self._log(st, "human", "request", st["task"].request)
        self._reply(st)
        return conv

    def say(self, st: dict, text: str) -> Conversation:
        """The participant's answer (after a question) or correction (after a box)."""
        from sinvig_jax.agent import MAX_HISTORY_TURNS, correction_turns

        conv = self._current(st)
        text = _clean(text)
        if not text:
            raise ValueError("type an answer first")
        if conv.owed is not None:
            raise ValueError("the model has not replied yet: reload the page and enter your name again")
        if conv.question is not None:
            self._log(st, "human", "answer", text)
        elif conv.box is not None:
            if len(correction_turns(conv.turns, text)) > MAX_HISTORY_TURNS:  # before it is logged
                raise ValueError("this conversation is too long for another correction: go on to the next model")
            self._log(st, "human", "correction", text)
        else:
            raise ValueError("the model has not spoken yet")
        self._reply(st)
        return conv

    def _reply(self, st: dict) -> None:
        """The model's reply it owes: its next step after the request or an answer, or grounding again
        after a correction (the agent sees the logged dialogue only)."""
        conv = self._current(st)
        if conv.owed is None:
            return
        agent, task = self.agents[conv.model], st["task"]
        with self._lock:
            if conv.owed == "step":
                reply = agent.step(task.image, task.request, conv.turns)
            else:
                reply = agent.correct(task.image, task.request, conv.turns[:-1], conv.box, conv.turns[-1][1])
        if reply.kind == "question":
            self._log(st, "agent", "question", reply.text, None, reply.p_yes, reply.latency_s)
        else:
            self._log(st, "agent", "box", None, reply.box, reply.p_yes, reply.latency_s)

    def finish_conversation(self, st: dict) -> None:
        conv = self._current(st)
        if conv.owed is not None:
            raise ValueError("the model has not replied yet: reload the page and enter your name again")
        if conv.box is None:
            raise ValueError("this model has not answered with a box yet: answer its question first")
        target = st["task"].target_box
        iou = box_iou(conv.box, target) if target is not None else None
        n = self.db.write("INSERT OR REPLACE INTO outcomes SELECT ?,?,?,?,?,?,?,?,?,? WHERE EXISTS (SELECT 1 FROM "
                          "participants WHERE id=? AND session=? AND finished IS NULL)",
                          (st["pid"], conv.model, st["slot"], sum(q != _correction_q() for q, _ in conv.turns),
                           conv.corrections, json.dumps([round(float(v), 2) for v in conv.box]), iou,
                           None if iou is None else int(iou > SUCCESS_IOU), float(np.mean(conv.latencies)),
                           time.time(), st["pid"], st["session"]))
        if n != 1:
            raise self._moved(st)
        st["slot"] += 1

    def rank(self, st: dict, labels: list[str]) -> None:
        if st["slot"] < len(st["convs"]):
            raise ValueError("talk to all three models before ranking them")
        ranks = ranks_of(labels)  # ValueError for a pattern the study does not allow
        with self.db.connect() as conn:  # the participant's end and the three rows in one transaction
            if conn.execute("UPDATE participants SET finished=? WHERE id=? AND session=? AND finished IS NULL",
                            (time.time(), st["pid"], st["session"])).rowcount != 1:
                raise self._moved(st)  # rolled back
            for slot, (model, label, r) in enumerate(zip(st["order"], labels, ranks, strict=True)):
                conn.execute("INSERT OR REPLACE INTO rankings VALUES (?,?,?,?,?,?)",
                             (st["pid"], model, slot, label, r, time.time()))


def _correction_q() -> str:
    from sinvig_jax.agent import CORRECTION_QUESTION

    return CORRECTION_QUESTION


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------
_STATUS = "CASE WHEN p.finished IS NULL THEN 'unfinished' ELSE 'finished' END"
EXPORTS = {  # table -> the query its CSV holds (the tabs' session tokens and the images stay out)
    "participants": "SELECT p.id, p.name, p.created, p.image_id, p.source, p.request, p.target_box, p.width, "
                    f"p.height, p.model_order, p.finished, p.resumes, {_STATUS} AS status, (SELECT COUNT(*) FROM "
                    "outcomes o WHERE o.participant_id = p.id) AS conversations_done FROM participants p "
                    "ORDER BY p.created",
    "turns": f"SELECT t.*, {_STATUS} AS participant_status FROM turns t LEFT JOIN participants p "
             "ON p.id = t.participant_id ORDER BY t.id",
    "outcomes": f"SELECT o.*, {_STATUS} AS participant_status FROM outcomes o LEFT JOIN participants p "
                "ON p.id = o.participant_id ORDER BY o.created",
    "rankings": "SELECT * FROM rankings ORDER BY created, slot",
}
UNFINISHED_NOTE = ("figures are over finished participants (ranking submitted) only; an unfinished participant's "
                   "conversations are counted per model in unfinished_conversations and left out of every figure")


def summarize(db: StudyDB) -> dict:
    """{'participants': {total, finished, unfinished}, 'note', 'models': per model rows}. Each row is over
    the finished participants only: participants ranked, mean rank, pairwise win rates, conversations,
    success rate, questions, latency; plus `unfinished_conversations`, the conversations of participants
    who have not finished (left out of the figures: a partial run sees the models in a partial order)."""
    parts = db.rows("SELECT id, model_order, finished FROM participants")
    finished = {p["id"] for p in parts if p["finished"] is not None}
    ranks = [r for r in db.rows("SELECT participant_id, model, rank FROM rankings") if r["participant_id"] in finished]
    all_outcomes = db.rows("SELECT * FROM outcomes")
    outcomes = [o for o in all_outcomes if o["participant_id"] in finished]
    models = sorted({m for p in parts for m in json.loads(p["model_order"])} | {o["model"] for o in all_outcomes})
    by_pid: dict[str, dict[str, float]] = {}
    for r in ranks:
        by_pid.setdefault(r["participant_id"], {})[r["model"]] = r["rank"]
    rows = []
    for m in models:
        mine = [r["rank"] for r in ranks if r["model"] == m]
        outs = [o for o in outcomes if o["model"] == m]
        succ = [o["success"] for o in outs if o["success"] is not None]
        row = {"model": m, "ranked_by": len(mine), "mean_rank": float(np.mean(mine)) if mine else None,
               "conversations": len(outs), "success_rate": float(np.mean(succ)) if succ else None,
               "mean_questions": float(np.mean([o["questions"] for o in outs])) if outs else None,
               "mean_latency_s": float(np.mean([o["mean_latency_s"] for o in outs])) if outs else None,
               "unfinished_conversations": sum(o["model"] == m and o["participant_id"] not in finished
                                               for o in all_outcomes)}
        for other in models:
            if other == m:
                continue
            pairs = [(d[m], d[other]) for d in by_pid.values() if m in d and other in d]
            wins = [1.0 if a < b else 0.5 if a == b else 0.0 for a, b in pairs]
            row[f"win_rate_vs_{other}"] = float(np.mean(wins)) if wins else None
        rows.append(row)
    return {"participants": {"total": len(parts), "finished": len(finished), "unfinished": len(parts) - len(finished)},
            "note": UNFINISHED_NOTE, "models": rows}


def export(db: StudyDB, out_dir: str) -> dict[str, str]:
    """participants/turns/outcomes/rankings.csv (each participant's status: finished or unfinished) and
    summary.csv (per model) / summary.json (with the participant counts); every file written atomically."""
    os.makedirs(out_dir, exist_ok=True)
    files = {}
    for table, query in EXPORTS.items():
        cur = db.connect().execute(query)
        keys = [d[0] for d in cur.description]
        files[table] = _write_csv(os.path.join(out_dir, f"{table}.csv"), [dict(r) for r in cur.fetchall()], keys)
    summary = summarize(db)
    keys = list(dict.fromkeys(k for row in summary["models"] for k in row))
    files["summary"] = _write_csv(os.path.join(out_dir, "summary.csv"), summary["models"], keys)
    files["summary_json"] = _write_atomic(os.path.join(out_dir, "summary.json"),
                                          lambda f: json.dump(summary, f, indent=1))
    return files


def _write_csv(path: str, rows: list[dict], keys: list[str]) -> str:
    def write(f):
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)

    return _write_atomic(path, write)


def _write_atomic(path: str, write) -> str:
    """write(text file) into a temp file, fsync, rename: a reader never sees half a file."""
    from data_pipelines.records import remove_stale_temps

    remove_stale_temps(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------------
# Drawing and tasks
# --------------------------------------------------------------------------------------------------
def annotate(image: Image.Image, target=None, box=None) -> Image.Image:
    """The image scaled up to DISPLAY_SIDE, the target in green and the model's box in red."""
    scale = max(1.0, DISPLAY_SIDE / max(image.size))
    out = image.convert("RGB").resize((round(image.width * scale), round(image.height * scale)), Image.NEAREST)
    draw = ImageDraw.Draw(out)
    for b, colour in ((target, (0, 200, 0)), (box, (255, 0, 0))):
        if b is not None:
            x0, y0, x1, y1 = (float(v) * scale for v in b)
            draw.rectangle([x0, y0, max(x0, x1), max(y0, y1)], outline=colour, width=3)
    return out


def load_tasks(data_dir: str, split: str = "hri") -> list[Task]:
    from data_pipelines.records import read_records
    from sinvig_jax.agent import prepare_image

    path = os.path.join(data_dir, f"{split}.arrayrecord")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"study split {path!r} does not exist")
    tasks = []
    for r in read_records(path):
        if r.target >= 0 and r.request:
            tasks.append(Task(prepare_image(r.image).image, r.request, np.asarray(r.boxes[r.target], np.float32),
                              r.image_id, "hri"))
    return tasks


# --------------------------------------------------------------------------------------------------
# The Gradio UI
# --------------------------------------------------------------------------------------------------
def build_ui(study: Study):
    import gradio as gr

    def status_of(st) -> str:
        conv = st["convs"][st["slot"]]
        who = f"Model {st['slot'] + 1} of 3"
        if conv.box is not None:
            fixed = f" after {conv.corrections} correction{'s' * (conv.corrections > 1)}" if conv.corrections else ""
            line = (f"**{who}** answered with a box (red){fixed}. Correct it by typing, or go on to the next "
                    "model.")
        else:
            line = f"**{who}** asks (question {len(conv.turns) + 1}): {conv.question}"
        return line + "\n\n" + whoami(st)

    def whoami(st) -> str:
        return (f"_Participant {st['name']}, code {st['pid']}: after a reload, enter your name "
                f"{'or ' * (st['name'] != ANONYMOUS)}this code again to go on where you stopped._")

    def view(st, error: str = "", note: str = ""):
        """Everything the chat screen shows for state `st`."""
        conv = st["convs"][st["slot"]]
        done = conv.box is not None
        img = annotate(st["task"].image, st["task"].target_box, conv.box)
        text = (f"**{note}**\n\n" if note else "") + status_of(st) + (f"\n\n**{error}**" if error else "")
        return (st, gr.update(visible=False), gr.update(visible=True), gr.update(visible=False), img,
                conv.messages, text, "", gr.update(interactive=done, value="Next model" if st["slot"] < 2
                                                   else "Rank the models"))

    def rank_view(st):
        return (st, gr.update(visible=False), gr.update(visible=False), gr.update(visible=True), None, [], "", "",
                gr.update())

    def start(name, source, upload, request):
        """A new participant, or the unfinished one this name / code belongs to, where they stopped."""
        note = ""
        try:
            code = " ".join((name or "").split())
            st = study.resume(code)
            if st is not None:
                note = f"Welcome back, {st['name']}: you go on where you stopped."
            else:
                if code and study.finished_before(code):
                    note = f"{code!r} has finished the study before: this is a new participant of that name."
                if source == "Upload an image":
                    if upload is None:
                        raise ValueError("choose an image to upload")
                    if not (request or "").strip():
                        raise ValueError("type what you want the robot to hand you")
                    from sinvig_jax.agent import prepare_image

                    task = Task(prepare_image(np.asarray(upload.convert("RGB"))).image, " ".join(request.split()),
                                None, f"upload-{uuid.uuid4().hex[:8]}", "upload")
                else:
                    task = study.next_task()
                st = study.begin(code, task)
            if st["slot"] < 3:
                study.open_conversation(st)
        except ValueError as e:
            return (None, gr.update(visible=True), gr.update(visible=False), gr.update(visible=False), None, [],
                    "", "", gr.update(), f"**{e}**", "")
        if st["slot"] >= 3:
            return (*rank_view(st), "", f"**{note}** Rank the three robots.\n\n{whoami(st)}")
        return (*view(st, note=note), "", "")

    def send(st, text):
        try:
            study.say(st, text)
        except ValueError as e:
            return view(st, str(e))
        return view(st)

    def next_model(st):
        try:
            study.finish_conversation(st)
        except ValueError as e:
            return (*view(st, str(e)), gr.update(visible=False))
        if st["slot"] >= 3:
            return (*rank_view(st), gr.update(visible=True))
        try:
            study.open_conversation(st)
        except ValueError as e:
            return (*view(st, str(e)), gr.update(visible=False))
        return (*view(st), gr.update(visible=False))

    def submit_ranking(st, r1, r2, r3):
        try:
            study.rank(st, [r1, r2, r3])
        except ValueError as e:
            return gr.update(), gr.update(), f"**{e}**"
        return gr.update(visible=False), gr.update(visible=True), ""

    with gr.Blocks(title="SInViG study", analytics_enabled=False) as demo:
        state = gr.State(None)
        gr.Markdown("# Which robot understands you best?")
        with gr.Column(visible=True, elem_id="screen-welcome") as welcome:
            gr.Markdown("You will see a table and one object marked in **green**: ask a robot for it. Three "
                        "robots take turns; each may ask you questions, then points at an object with a red box. "
                        "You may correct it. At the end, rank the three robots.")
            name = gr.Textbox(label="Your name or participant code", elem_id="name")
            source = gr.Radio(["Study image", "Upload an image"], value="Study image", label="Image",
                              elem_id="source")
            upload = gr.Image(label="Your image (for an upload)", type="pil", elem_id="upload")
            request = gr.Textbox(label="Your request (for an upload)", elem_id="request")
            start_btn = gr.Button("Start", variant="primary", elem_id="start")
            welcome_msg = gr.Markdown(elem_id="welcome-msg")
        with gr.Column(visible=False, elem_id="screen-chat") as chat_screen:
            with gr.Row():
                image = gr.Image(label="The table", interactive=False, elem_id="scene", height=DISPLAY_SIDE)
                with gr.Column():
                    chat = gr.Chatbot(label="Conversation", elem_id="chat", height=DISPLAY_SIDE)
                    status = gr.Markdown(elem_id="status")
            answer = gr.Textbox(label="Your answer", elem_id="answer", placeholder="type and press Send")
            with gr.Row():
                send_btn = gr.Button("Send", variant="primary", elem_id="send")
                next_btn = gr.Button("Next model", interactive=False, elem_id="next")
        with gr.Column(visible=False, elem_id="screen-rank") as rank_screen:
            gr.Markdown("Rank the three robots. Ties: give two the same label (best + best + worst, or best + "
                        "worst + worst), or all three the same.")
            ranks = [gr.Radio(list(LABELS), label=f"Model {k}", elem_id=f"rank-{k}") for k in (1, 2, 3)]
            rank_btn = gr.Button("Submit ranking", variant="primary", elem_id="submit-ranking")
            rank_msg = gr.Markdown(elem_id="rank-msg")
        with gr.Column(visible=False, elem_id="screen-done") as done_screen:
            gr.Markdown("Thank you! Your answers are saved.", elem_id="thanks")
            again = gr.Button("Next participant", elem_id="again")

        chat_out = [state, welcome, chat_screen, rank_screen, image, chat, status, answer, next_btn]
        start_btn.click(start, [name, source, upload, request], [*chat_out, welcome_msg, rank_msg])
        send_btn.click(send, [state, answer], chat_out)
        answer.submit(send, [state, answer], chat_out)
        next_btn.click(next_model, [state], [*chat_out, rank_screen])
        rank_btn.click(submit_ranking, [state, *ranks], [rank_screen, done_screen, rank_msg])
        again.click(lambda: (None, gr.update(visible=True), gr.update(visible=False), *([None] * 3)), None,
                    [state, welcome, done_screen, *ranks])
    return demo


def load_agents(paths: list[str], *, warmup: bool = True) -> dict:
    from sinvig_jax.agent import Agent

    agents = {}
    for k, path in enumerate(paths):
        if not os.path.exists(path):
            raise cli.UserError(f"checkpoint {path!r} does not exist")
        name = os.path.basename(os.path.normpath(path)) or path
        if name in agents:
            name = f"{name}#{k}"
        agents[name] = Agent.load(path, warmup="single" if warmup else False)
    return agents


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.hri_app", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", nargs=3, metavar="DIR", help="the three models to compare")
    p.add_argument("--db", required=True, help="SQLite file (created if missing)")
    p.add_argument("--data", default="data/tabletop", help="world dir holding the study split")
    p.add_argument("--split", default="hri")
    p.add_argument("--export", default=None, metavar="DIR", help="write the CSV tables and summary, then exit")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--seed", type=int, default=None, help="model-order shuffling seed (default: random)")
    p.add_argument("--no_warmup", action="store_true", help="skip compiling at load (the first turns are slow)")
    cli.add_debug_flag(p)
    a = p.parse_args(argv)

    def run() -> int:
        if a.export:
            if not os.path.isfile(a.db):
                raise cli.UserError(f"database {a.db!r} does not exist")
            db = StudyDB(a.db)
            for what, path in export(db, a.export).items():
                print(f"{what}: {path}")
            counts = summarize(db)["participants"]
            print(f"participants: {counts['finished']} finished, {counts['unfinished']} unfinished (left out of the "
                  "summary)")
            return 0
        if not a.checkpoints:
            raise cli.UserError("give --checkpoints A B C (or --export DIR)")
        tasks = load_tasks(a.data, a.split) if a.data else []
        study = Study(load_agents(a.checkpoints, warmup=not a.no_warmup), StudyDB(a.db), tasks,
                      seed=a.seed if a.seed is not None else int.from_bytes(os.urandom(4), "little"))
        print(f"study: {len(tasks)} images, models {sorted(study.agents)} (shown shuffled), db {a.db}", flush=True)
        build_ui(study).launch(server_name=a.host, server_port=a.port, share=False, show_error=True)
        return 0

    return cli.run(run, debug=a.debug)


if __name__ == "__main__":
    sys.exit(main())
