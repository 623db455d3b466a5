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
so a crash or a reload loses nothing already answered. `--export DIR` writes participants.csv,
turns.csv, outcomes.csv, rankings.csv and summary.csv / summary.json: per model the mean rank
(ties share their places), pairwise win rates (a tie is half a win), success rate (IoU > 0.5), mean
questions and mean latency. Offline: Gradio analytics off, no hub calls; loopback by default.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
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
  target_box TEXT, width INTEGER, height INTEGER, model_order TEXT, finished REAL);
CREATE TABLE IF NOT EXISTS turns (
  id INTEGER PRIMARY KEY AUTOINCREMENT, participant_id TEXT, model TEXT, slot INTEGER, turn INTEGER,
  speaker TEXT, kind TEXT, text TEXT, box TEXT, p_yes REAL, latency_s REAL, created REAL);
CREATE TABLE IF NOT EXISTS outcomes (
  participant_id TEXT, model TEXT, slot INTEGER, questions INTEGER, corrections INTEGER, final_box TEXT,
  iou REAL, success INTEGER, mean_latency_s REAL, created REAL, PRIMARY KEY (participant_id, model));
CREATE TABLE IF NOT EXISTS rankings (
  participant_id TEXT, model TEXT, slot INTEGER, label TEXT, rank REAL, created REAL,
  PRIMARY KEY (participant_id, model));
"""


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
    """The study's tables; one connection per thread (Gradio runs handlers in a thread pool)."""

    def __init__(self, path: str):
        self.path = path
        self._local = threading.local()
        with self.connect() as conn:
            conn.executescript(SCHEMA)

    def connect(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.row_factory = sqlite3.Row
            self._local.conn = conn
        return conn

    def write(self, sql: str, args=()) -> None:
        with self.connect() as conn:  # one transaction: committed on success, rolled back on error
            conn.execute(sql, args)

    def rows(self, sql: str, args=()) -> list[dict]:
        return [dict(r) for r in self.connect().execute(sql, args).fetchall()]


# --------------------------------------------------------------------------------------------------
# The study (no UI): one participant's three conversations and ranking
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Task:
    image: Image.Image
    request: str
    target_box: np.ndarray | None  # pixel xyxy; None for an upload
    image_id: str
    source: str  # 'hri' | 'upload'


@dataclasses.dataclass
class Conversation:
    model: str
    turns: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    question: str | None = None  # the model's pending question
    box: np.ndarray | None = None
    corrections: int = 0
    latencies: list[float] = dataclasses.field(default_factory=list)
    messages: list[dict] = dataclasses.field(default_factory=list)  # the chat as shown


class Study:
    """Agents by (hidden) name, a task source and the database."""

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
        """A participant's state: the task, the hidden shuffled order and three empty conversations."""
        order = list(self.agents)
        self.rng.shuffle(order)
        pid = uuid.uuid4().hex[:12]
        self.db.write("INSERT INTO participants VALUES (?,?,?,?,?,?,?,?,?,?,NULL)",
                      (pid, name, time.time(), task.image_id, task.source, task.request,
                       json.dumps(None if task.target_box is None else [float(v) for v in task.target_box]),
                       task.image.width, task.image.height, json.dumps(order)))
        return {"pid": pid, "task": task, "order": order, "slot": 0,
                "convs": [Conversation(m) for m in order]}

    def _log(self, st: dict, speaker: str, kind: str, text: str | None, box=None, p_yes=None, latency=None):
        conv = st["convs"][st["slot"]]
        self.db.write("INSERT INTO turns (participant_id, model, slot, turn, speaker, kind, text, box, p_yes, "
                      "latency_s, created) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                      (st["pid"], conv.model, st["slot"], len(conv.turns), speaker, kind, text,
                       json.dumps(None if box is None else [round(float(v), 2) for v in box]), p_yes, latency,
                       time.time()))

    def open_conversation(self, st: dict) -> Conversation:
        """The current model hears the request and takes its first action."""
        conv = st["convs"][st["slot"]]
        if not conv.messages:
            conv.messages.append({"role": "user", "content": st["task"].request})
            self._log(st, "human", "request", st["task"].request)
            self._act(st)
        return conv

    def say(self, st: dict, text: str) -> Conversation:
        """The participant's answer (after a question) or correction (after a box)."""
        from sinvig_jax.agent import correction_turns

        conv = st["convs"][st["slot"]]
        text = " ".join(str(text).split())
        if not text:
            raise ValueError("type an answer first")
        conv.messages.append({"role": "user", "content": text})
        if conv.question is not None:
            self._log(st, "human", "answer", text)
            conv.turns.append((conv.question, text))
            conv.question = None
            self._act(st)
        else:
            self._log(st, "human", "correction", text)
            conv.turns = list(correction_turns(conv.turns, text))
            conv.corrections += 1
            agent = self.agents[conv.model]
            with self._lock:
                reply = agent.correct(st["task"].image, st["task"].request, conv.turns[:-1], conv.box, text)
            self._record_box(st, conv, reply)
        return conv

    def _act(self, st: dict) -> None:
        conv = st["convs"][st["slot"]]
        with self._lock:
            reply = self.agents[conv.model].step(st["task"].image, st["task"].request, conv.turns)
        if reply.kind == "question":
            conv.question = reply.text
            conv.latencies.append(reply.latency_s)
            conv.messages.append({"role": "assistant", "content": reply.text})
            self._log(st, "agent", "question", reply.text, None, reply.p_yes, reply.latency_s)
        else:
            self._record_box(st, conv, reply)

    def _record_box(self, st: dict, conv: Conversation, reply) -> None:
        conv.box, conv.question = np.asarray(reply.box, np.float32), None
        conv.latencies.append(reply.latency_s)
        coords = ", ".join(f"{v:.0f}" for v in conv.box)
        conv.messages.append({"role": "assistant", "content": f"This one (the red box: {coords})."})
        self._log(st, "agent", "box", None, conv.box, reply.p_yes, reply.latency_s)

    def finish_conversation(self, st: dict) -> None:
        conv = st["convs"][st["slot"]]
        if conv.box is None:
            raise ValueError("this model has not answered with a box yet: answer its question first")
        target = st["task"].target_box
        iou = box_iou(conv.box, target) if target is not None else None
        self.db.write("INSERT OR REPLACE INTO outcomes VALUES (?,?,?,?,?,?,?,?,?,?)",
                      (st["pid"], conv.model, st["slot"], sum(q != _correction_q() for q, _ in conv.turns),
                       conv.corrections, json.dumps([round(float(v), 2) for v in conv.box]), iou,
                       None if iou is None else int(iou > SUCCESS_IOU), float(np.mean(conv.latencies)), time.time()))
        st["slot"] += 1

    def rank(self, st: dict, labels: list[str]) -> None:
        ranks = ranks_of(labels)  # ValueError for a pattern the study does not allow
        with self.db.connect() as conn:  # the three rows and the participant's end in one transaction
            for slot, (model, label, r) in enumerate(zip(st["order"], labels, ranks, strict=True)):
                conn.execute("INSERT OR REPLACE INTO rankings VALUES (?,?,?,?,?,?)",
                             (st["pid"], model, slot, label, r, time.time()))
            conn.execute("UPDATE participants SET finished=? WHERE id=?", (time.time(), st["pid"]))


def _correction_q() -> str:
    from sinvig_jax.agent import CORRECTION_QUESTION

    return CORRECTION_QUESTION


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------
def summarize(db: StudyDB) -> list[dict]:
    """Per model: participants ranked, mean rank, pairwise win rates, success rate, questions, latency."""
    ranks = db.rows("SELECT r.participant_id, r.model, r.rank FROM rankings r JOIN participants p "
                    "ON p.id = r.participant_id WHERE p.finished IS NOT NULL")
    outcomes = db.rows("SELECT * FROM outcomes")
    models = sorted({r["model"] for r in ranks} | {o["model"] for o in outcomes})
    by_pid: dict[str, dict[str, float]] = {}
    for r in ranks:
        by_pid.setdefault(r["participant_id"], {})[r["model"]] = r["rank"]
    out = []
    for m in models:
        mine = [r["rank"] for r in ranks if r["model"] == m]
        outs = [o for o in outcomes if o["model"] == m]
        succ = [o["success"] for o in outs if o["success"] is not None]
        row = {"model": m, "ranked_by": len(mine), "mean_rank": float(np.mean(mine)) if mine else None,
               "conversations": len(outs), "success_rate": float(np.mean(succ)) if succ else None,
               "mean_questions": float(np.mean([o["questions"] for o in outs])) if outs else None,
               "mean_latency_s": float(np.mean([o["mean_latency_s"] for o in outs])) if outs else None}
        for other in models:
            if other == m:
                continue
            pairs = [(d[m], d[other]) for d in by_pid.values() if m in d and other in d]
            wins = [1.0 if a < b else 0.5 if a == b else 0.0 for a, b in pairs]
            row[f"win_rate_vs_{other}"] = float(np.mean(wins)) if wins else None
        out.append(row)
    return out


def export(db: StudyDB, out_dir: str) -> dict[str, str]:
    os.makedirs(out_dir, exist_ok=True)
    files = {}
    for table in ("participants", "turns", "outcomes", "rankings"):
        rows = db.rows(f"SELECT * FROM {table}")
        files[table] = _write_csv(os.path.join(out_dir, f"{table}.csv"), rows,
                                  [d[0] for d in db.connect().execute(f"SELECT * FROM {table} LIMIT 0").description])
    summary = summarize(db)
    keys = list(dict.fromkeys(k for row in summary for k in row))
    files["summary"] = _write_csv(os.path.join(out_dir, "summary.csv"), summary, keys)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    files["summary_json"] = os.path.join(out_dir, "summary.json")
    return files


def _write_csv(path: str, rows: list[dict], keys: list[str]) -> str:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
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
            return (f"**{who}** answered with a box (red){fixed}. Correct it by typing, or go on to the next "
                    "model.")
        return f"**{who}** asks (question {len(conv.turns) + 1}): {conv.question}"

    def view(st, error: str = ""):
        """Everything the chat screen shows for state `st`."""
        conv = st["convs"][st["slot"]]
        done = conv.box is not None
        img = annotate(st["task"].image, st["task"].target_box, conv.box)
        return (st, gr.update(visible=False), gr.update(visible=True), gr.update(visible=False), img,
                conv.messages, status_of(st) + (f"\n\n**{error}**" if error else ""), "",
                gr.update(interactive=done, value="Next model" if st["slot"] < 2 else "Rank the models"))

    def start(name, source, upload, request):
        try:
            if source == "Upload an image":
                if upload is None:
                    raise ValueError("choose an image to upload")
                if not (request or "").strip():
                    raise ValueError("type what you want the robot to hand you")
                from sinvig_jax.agent import prepare_image

                task = Task(prepare_image(np.asarray(upload.convert("RGB"))).image, " ".join(request.split()), None,
                            f"upload-{uuid.uuid4().hex[:8]}", "upload")
            else:
                task = study.next_task()
            st = study.begin((name or "").strip() or "anonymous", task)
            study.open_conversation(st)
        except ValueError as e:
            return (None, gr.update(visible=True), gr.update(visible=False), gr.update(visible=False), None, [],
                    "", "", gr.update(), f"**{e}**")
        return (*view(st), "")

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
            return (st, gr.update(visible=False), gr.update(visible=False), gr.update(visible=True), None, [], "", "",
                    gr.update(), gr.update(visible=True))
        study.open_conversation(st)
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
        start_btn.click(start, [name, source, upload, request], [*chat_out, welcome_msg])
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
            for what, path in export(StudyDB(a.db), a.export).items():
                print(f"{what}: {path}")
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
