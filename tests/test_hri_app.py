"""The HRI study app: the ranking rules with ties, one whole study through the Study logic into SQLite
and its export (mean rank, win rates, success), a participant resumed after a crash (the Study dropped
between turns, or inside the agent's reply) giving the uninterrupted run's next actions, a finished
participant's name starting a new one, two tabs of one participant, an older database upgraded and
resumed, an unfinished participant in the export, and the same study in a real headless Chromium
(Debian's, driven by Selenium) against the Gradio app on loopback, with a reload in the middle and a
screenshot of each screen (marked slow: apt-get install -y chromium chromium-driver;
pip install -e ".[test,demo]"; python -m pytest -m slow tests/test_hri_app.py)."""

import copy
import csv
import json
import os
import shutil
import socket
import sqlite3
import time

import numpy as np
import pytest
from PIL import Image

from sinvig_jax.agent import Agent
from sinvig_jax.hri_app import SessionMoved, Study, StudyDB, Task, export, ranks_of

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHOTS = os.path.join(ROOT, "docs", "screenshots")


def test_ranks_with_the_papers_ties():
    assert ranks_of(["best", "middle", "worst"]) == [1.0, 2.0, 3.0]
    assert ranks_of(["worst", "best", "middle"]) == [3.0, 1.0, 2.0]
    assert ranks_of(["best", "best", "worst"]) == [1.5, 1.5, 3.0]  # tie + worst
    assert ranks_of(["worst", "best", "worst"]) == [2.5, 1.0, 2.5]  # best + tie
    assert ranks_of(["middle"] * 3) == [2.0, 2.0, 2.0]  # all tied
    for bad in (["best", "best", "middle"], ["middle", "middle", "worst"], ["best", "worst"], ["best", "ok", "x"]):
        with pytest.raises(ValueError):
            ranks_of(bad)


@pytest.fixture(scope="module")
def agents(tiny_inference_init, tokenizer):
    config, init = tiny_inference_init
    return {f"seed{k}": Agent(config, init(k), tokenizer, name=f"seed{k}", max_batch=1, enc_buckets=(96,))
            for k in range(3)}


def tasks(n=3):
    rng = np.random.default_rng(0)
    return [Task(Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)), "give me the red cup",
                 np.asarray([8, 8, 30, 40], np.float32), f"img{k}", "hri") for k in range(n)]


def _converse(study, st, answers=("the red one", "on the left", "yes", "no", "the big one")):
    conv = study.open_conversation(st)
    k = 0
    while conv.box is None:
        conv = study.say(st, answers[k % len(answers)])
        k += 1
    return conv


def test_study_writes_every_turn_and_exports(tmp_path, agents):
    db = StudyDB(str(tmp_path / "hri.sqlite"))
    study = Study(agents, db, tasks(), seed=1)
    orders = []
    for p, labels in enumerate([["best", "middle", "worst"], ["best", "best", "worst"]]):
        st = study.begin(f"p{p}", study.next_task())
        orders.append(st["order"])
        for slot in range(3):
            conv = _converse(study, st)
            if slot == 0:  # an online correction: the model grounds again
                conv = study.say(st, "no, the one on the right")
                assert conv.corrections == 1 and conv.box is not None
            study.finish_conversation(st)
        study.rank(st, labels)
    assert sorted(orders[0]) == sorted(agents)

    conn = sqlite3.connect(tmp_path / "hri.sqlite")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    parts = conn.execute("SELECT id, image_id, finished, model_order FROM participants").fetchall()
    assert len(parts) == 2 and all(f is not None for _, _, f, _ in parts)
    assert [p[1] for p in parts] == ["img0", "img1"]  # each participant gets the next unused image
    kinds = [r[0] for r in conn.execute("SELECT kind FROM turns WHERE participant_id=? ORDER BY id", (parts[0][0],))]
    assert kinds.count("request") == 3 and kinds.count("box") == 4 and kinds.count("correction") == 1
    assert kinds.count("question") == kinds.count("answer")
    assert conn.execute("SELECT COUNT(*) FROM turns WHERE speaker='agent' AND latency_s > 0").fetchone()[0] > 0
    assert conn.execute("SELECT COUNT(*) FROM outcomes").fetchone()[0] == 6
    ranks = conn.execute("SELECT model, rank FROM rankings WHERE participant_id=? ORDER BY slot",
                         (parts[1][0],)).fetchall()
    assert [r for _, r in ranks] == [1.5, 1.5, 3.0] and [m for m, _ in ranks] == json.loads(parts[1][3])

    files = export(db, str(tmp_path / "out"))
    summary = {r["model"]: r for r in json.load(open(files["summary_json"]))["models"]}
    assert set(summary) == set(agents)
    first = orders[0]
    expect = {first[0]: [1.0], first[1]: [2.0], first[2]: [3.0]}
    for m, r in zip(orders[1], [1.5, 1.5, 3.0], strict=True):
        expect[m].append(r)
    for m, rs in expect.items():
        assert summary[m]["mean_rank"] == pytest.approx(np.mean(rs))
        assert summary[m]["ranked_by"] == 2 and summary[m]["conversations"] == 2
        assert 0.0 <= summary[m]["success_rate"] <= 1.0 and summary[m]["mean_latency_s"] > 0
    a, b = first[0], first[2]  # a beat b in the first study; in the second, per its labels
    second = dict(zip(orders[1], [1.5, 1.5, 3.0], strict=True))
    wins = [1.0, 1.0 if second[a] < second[b] else 0.5 if second[a] == second[b] else 0.0]
    assert summary[a][f"win_rate_vs_{b}"] == pytest.approx(np.mean(wins))
    assert summary[a][f"win_rate_vs_{b}"] + summary[b][f"win_rate_vs_{a}"] == pytest.approx(1.0)
    with open(files["turns"]) as f:
        assert len(list(csv.DictReader(f))) == conn.execute("SELECT COUNT(*) FROM turns").fetchone()[0]


# -- resuming ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def patient_agents(agents):
    """The same three models, never sure (p_yes < 1.01): each asks three questions, then gives a box."""
    return {name: Agent(a.config, a.variables, a.tokenizer, name=name, max_batch=1, enc_buckets=(96,),
                        stop_threshold=1.01, max_turns=3) for name, a in agents.items()}


ANSWERS = ("the red one", "on the left", "the big one")
CORRECTION = "no, the one on the right"


class _Recorded:
    """Passes calls on to an agent and records what it is given: the agent's action is a function of
    that (and its weights) alone. With `dies_at` the app dies (raises) on that step, its reply unlogged."""

    def __init__(self, agent, calls: list, dies_at: int | None = None):
        self.agent, self.calls, self.dies_at, self.steps = agent, calls, dies_at, 0

    def step(self, image, request, turns):
        self.calls.append(("step", self.agent.name, np.asarray(image).tobytes(), request, tuple(turns)))
        self.steps += 1
        if self.steps == self.dies_at:
            raise RuntimeError("the app died here")
        return self.agent.step(image, request, turns)

    def correct(self, image, request, turns, box, text):
        self.calls.append(("correct", self.agent.name, np.asarray(image).tobytes(), request, tuple(turns),
                           np.asarray(box, np.float32).tobytes(), text))
        return self.agent.correct(image, request, turns, box, text)


def recorded(agents, calls, dies_at=None):
    return {m: _Recorded(a, calls, dies_at) for m, a in agents.items()}


def _turn_rows(path):
    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT slot, turn, speaker, kind, text, box FROM turns ORDER BY id").fetchall()


def _same_conversation(a, b, timings=True):
    """Equal conversations (the latencies too, unless `timings` is off: a rerun's differ)."""
    for field in ("model", "turns", "question", "corrections", "messages", "owed") + ("latencies",) * timings:
        assert getattr(a, field) == getattr(b, field), field
    assert (a.box is None) == (b.box is None) and (a.box is None or np.array_equal(a.box, b.box))


def test_a_crashed_participant_resumes_with_the_uninterrupted_next_actions(tmp_path, patient_agents):
    def start(path, agents):
        study = Study(agents, StudyDB(str(path)), tasks(), seed=3)
        st = study.begin("P7", study.next_task())
        study.open_conversation(st)
        return study, st

    def go_on(study, st, answers):  # the rest of model 1 (with a correction), then model 2's first action
        for a in answers:
            study.say(st, a)
        study.say(st, CORRECTION)
        study.finish_conversation(st)
        study.open_conversation(st)
        return st

    ref_calls = []  # the uninterrupted run: every agent call's inputs
    ref_study, ref = start(tmp_path / "ref.sqlite", recorded(patient_agents, ref_calls))
    go_on(ref_study, ref, ANSWERS)
    assert ref["convs"][0].corrections == 1 and ref["convs"][0].box is not None and ref["slot"] == 1
    assert [c[0] for c in ref_calls] == ["step"] * 4 + ["correct", "step"]

    # the Study dropped after two answers: nothing in memory survives, a new one (another seed) resumes
    path, calls = tmp_path / "hri.sqlite", []
    study, st = start(path, recorded(patient_agents, calls))
    for a in ANSWERS[:2]:
        study.say(st, a)
    left, pid = copy.deepcopy(st["convs"]), st["pid"]
    del study, st
    again = Study(recorded(patient_agents, calls), StudyDB(str(path)), tasks(), seed=99)
    st = again.resume("p7")  # names match case-insensitively
    assert st["pid"] == pid and st["slot"] == 0 and st["order"] == ref["order"]
    assert st["task"].request == ref["task"].request and np.array_equal(st["task"].target_box, ref["task"].target_box)
    assert np.array_equal(np.asarray(st["task"].image), np.asarray(ref["task"].image))
    for a, b in zip(st["convs"], left, strict=True):
        _same_conversation(a, b)
    assert st["convs"][0].question is not None and len(st["convs"][0].turns) == 2
    n = len(_turn_rows(path))
    again.open_conversation(st)  # nothing was owed: no new turn, no agent call
    assert len(_turn_rows(path)) == n and len(calls) == 3
    go_on(again, st, ANSWERS[2:])
    assert calls == ref_calls  # the agent was given exactly what the uninterrupted run gave it
    for a, b in zip(st["convs"], ref["convs"], strict=True):
        _same_conversation(a, b, timings=False)
    assert _turn_rows(path) == _turn_rows(tmp_path / "ref.sqlite")  # every turn, text and box alike

    # the app dies inside the model's reply to the second answer: a resume computes that reply
    path, calls = tmp_path / "died.sqlite", []
    study, st = start(path, recorded(patient_agents, calls, dies_at=3))
    study.say(st, ANSWERS[0])
    with pytest.raises(RuntimeError, match="died"):
        study.say(st, ANSWERS[1])
    again = Study(recorded(patient_agents, calls), StudyDB(str(path)), tasks(), seed=99)
    st = again.resume("P7")
    assert st["convs"][0].owed == "step" and st["convs"][0].question is None
    again.open_conversation(st)
    assert st["convs"][0].question == ref["convs"][0].turns[2][0] and st["convs"][0].owed is None
    go_on(again, st, ANSWERS[2:])
    assert calls[:3] + calls[4:] == ref_calls and calls[3] == calls[2]  # the step that died, given again
    assert _turn_rows(path) == _turn_rows(tmp_path / "ref.sqlite")
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT resumes FROM participants").fetchone()[0] == 1


def test_a_finished_participant_is_not_resumed_and_their_name_starts_a_new_one(tmp_path, agents):
    study = Study(agents, StudyDB(str(tmp_path / "hri.sqlite")), tasks(), seed=1)
    st = study.begin("p1", study.next_task())
    for _ in range(3):
        _converse(study, st)
        study.finish_conversation(st)
    study.rank(st, ["best", "middle", "worst"])
    assert study.resume("p1") is None and study.finished_before("P1") == 1
    with pytest.raises(ValueError, match="has finished the study"):
        study.resume(st["pid"])  # by its code: refused, it is over
    with pytest.raises(SessionMoved, match="has finished"):
        study.rank(st, ["best", "best", "worst"])  # a second ranking from the same tab changes nothing
    new = study.begin("p1", study.next_task())
    assert new["pid"] != st["pid"] and new["task"].image_id == "img1"
    assert study.resume("p1")["pid"] == new["pid"]  # the name's newest participant, unfinished
    with sqlite3.connect(tmp_path / "hri.sqlite") as conn:
        assert conn.execute("SELECT label FROM rankings WHERE participant_id=? ORDER BY slot",
                            (st["pid"],)).fetchall() == [("best",), ("middle",), ("worst",)]


def test_two_tabs_of_one_participant_never_interleave(tmp_path, patient_agents):
    path = tmp_path / "hri.sqlite"
    study = Study(patient_agents, StudyDB(str(path)), tasks(), seed=4)
    tab1 = study.begin("p2", study.next_task())
    study.open_conversation(tab1)
    study.say(tab1, ANSWERS[0])
    tab2 = study.resume("p2")  # a second tab (or a reload): the same state
    assert tab2["pid"] == tab1["pid"] and tab2["order"] == tab1["order"]
    _same_conversation(tab2["convs"][0], tab1["convs"][0])
    rows = _turn_rows(path)
    with pytest.raises(SessionMoved, match="another tab"):
        study.say(tab1, ANSWERS[1])
    assert _turn_rows(path) == rows and len(tab1["convs"][0].turns) == 1  # nothing written, nothing applied
    study.say(tab2, ANSWERS[1])
    tab3 = study.resume(tab1["pid"])  # by the code: takes it over from tab 2
    with pytest.raises(SessionMoved):
        study.say(tab2, ANSWERS[2])
    study.say(tab3, ANSWERS[2])
    study.say(tab3, CORRECTION)
    assert tab3["convs"][0].box is not None and tab3["convs"][0].corrections == 1
    kinds = [r[3] for r in _turn_rows(path)]
    assert kinds == ["request", "question", "answer", "question", "answer", "question", "answer", "box",
                     "correction", "box"]
    tab4 = study.resume("p2")  # after a correction: the corrected dialogue and box
    _same_conversation(tab4["convs"][0], tab3["convs"][0])
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT resumes FROM participants").fetchone()[0] == 3


def test_an_older_database_is_upgraded_and_its_participant_resumed(tmp_path, agents):
    path = str(tmp_path / "old.sqlite")
    task = tasks()[2]
    with sqlite3.connect(path) as conn:  # the first schema: no session / resumes columns, no images
        conn.execute("CREATE TABLE participants (id TEXT PRIMARY KEY, name TEXT, created REAL, image_id TEXT, "
                     "source TEXT, request TEXT, target_box TEXT, width INTEGER, height INTEGER, model_order TEXT, "
                     "finished REAL)")
        conn.execute("INSERT INTO participants VALUES (?,?,?,?,?,?,?,?,?,?,NULL)",
                     ("abc123", "p3", 1.0, task.image_id, "hri", task.request, json.dumps([8, 8, 30, 40]), 64, 48,
                      json.dumps(sorted(agents))))
    db = StudyDB(path)
    conn = sqlite3.connect(path)
    conn.executemany("INSERT INTO turns (participant_id, model, slot, turn, speaker, kind, text, box, p_yes, latency_s,"
                     " created) VALUES ('abc123',?,0,0,?,?,?,'null',?,?,2.0)",
                     [(sorted(agents)[0], "human", "request", task.request, None, None),
                      (sorted(agents)[0], "agent", "question", "is it red?", 0.3, 0.25)])
    conn.commit()
    with pytest.raises(ValueError, match="neither in the database nor among the study images"):
        Study(agents, db, []).resume("p3")  # without --data its image is nowhere: refused, nothing taken over
    assert conn.execute("SELECT resumes, session FROM participants").fetchone() == (0, None)
    st = Study(agents, db, tasks()).resume("p3")
    conv = st["convs"][0]
    assert st["order"] == sorted(agents) and st["slot"] == 0 and conv.question == "is it red?"
    assert conv.latencies == [0.25] and [m["role"] for m in conv.messages] == ["user", "assistant"]
    assert np.array_equal(np.asarray(st["task"].image), np.asarray(task.image))
    assert conn.execute("SELECT resumes FROM participants").fetchone()[0] == 1


def test_export_counts_an_unfinished_participant_apart(tmp_path, agents):
    db = StudyDB(str(tmp_path / "hri.sqlite"))
    study = Study(agents, db, tasks(), seed=5)
    done = study.begin("done", study.next_task())
    for _ in range(3):
        _converse(study, done)
        study.finish_conversation(done)
    study.rank(done, ["best", "middle", "worst"])
    half = study.begin("half", study.next_task())  # one conversation finished, the second begun
    _converse(study, half)
    study.finish_conversation(half)
    study.open_conversation(half)
    resumed = study.resume("half")  # where they stopped: model 2's conversation
    assert resumed["slot"] == 1
    for a, b in zip(resumed["convs"], half["convs"], strict=True):
        _same_conversation(a, b)

    files = export(db, str(tmp_path / "out"))
    with open(files["participants"]) as f:
        parts = {r["name"]: r for r in csv.DictReader(f)}
    assert (parts["done"]["status"], parts["done"]["conversations_done"]) == ("finished", "3")
    assert (parts["half"]["status"], parts["half"]["conversations_done"]) == ("unfinished", "1")
    assert "session" not in parts["half"]
    summary = json.load(open(files["summary_json"]))
    assert summary["participants"] == {"total": 2, "finished": 1, "unfinished": 1}
    assert "unfinished" in summary["note"]
    by_model = {r["model"]: r for r in summary["models"]}
    for slot, m in enumerate(done["order"]):
        assert by_model[m]["mean_rank"] == slot + 1.0 and by_model[m]["ranked_by"] == 1
        assert by_model[m]["conversations"] == 1  # the finished participant's only
        assert by_model[m]["unfinished_conversations"] == int(m == half["order"][0])
    with open(files["summary"]) as f:
        assert "unfinished_conversations" in next(csv.reader(f))
    with open(files["outcomes"]) as f:
        statuses = sorted(r["participant_status"] for r in csv.DictReader(f))
    assert statuses == ["finished"] * 3 + ["unfinished"]
    with open(files["turns"]) as f:
        turns = [r for r in csv.DictReader(f) if r["participant_id"] == half["pid"]]
    assert turns and {r["participant_status"] for r in turns} == {"unfinished"}
    assert not [f for f in os.listdir(tmp_path / "out") if ".tmp-" in f]


# -- in a real browser -------------------------------------------------------------------------------
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # Gradio, Chromium, nine model turns and a reload: 126-142 s on the 2 cores at load 10-13
@pytest.mark.skipif(not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
                    reason="needs Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)")
def test_whole_study_in_a_browser(tmp_path, agents):
    pytest.importorskip("gradio")
    pytest.importorskip("selenium")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    from sinvig_jax.hri_app import build_ui

    db_path = str(tmp_path / "hri.sqlite")
    study = Study(agents, StudyDB(db_path), tasks(), seed=2)
    demo = build_ui(study)
    port = _free_port()
    demo.launch(server_name="127.0.0.1", server_port=port, prevent_thread_lock=True, quiet=True)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", "--window-size=1280,1000", f"--user-data-dir={tmp_path / 'chrome'}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    wait = WebDriverWait(driver, 120)
    shots = tmp_path / "shots"
    shots.mkdir()

    def visible(elem_id):
        return wait.until(ec.visibility_of_element_located((By.ID, elem_id)))

    def click(elem_id):
        wait.until(ec.element_to_be_clickable((By.CSS_SELECTOR, f"#{elem_id}"))).click()

    def status_text():
        return driver.find_element(By.ID, "status").text

    try:
        driver.get(f"http://127.0.0.1:{port}/")
        visible("screen-welcome")
        wait.until(lambda d: d.execute_script("return document.readyState") == "complete")
        time.sleep(2)  # the page's script connects to the app's event stream after the page has loaded
        visible("name").find_element(By.TAG_NAME, "textarea").send_keys("browser participant")
        driver.save_screenshot(str(shots / "hri_1_welcome.png"))
        click("start")
        visible("screen-chat")
        for slot in range(3):
            wait.until(lambda d, s=slot: f"Model {s + 1} of 3" in status_text())
            driver.save_screenshot(str(shots / f"hri_2_model{slot + 1}_start.png")) if slot == 0 else None
            if slot == 1:  # a reload: the same name goes on with model 2, its chat as it was
                chat_before = driver.find_element(By.ID, "chat").text
                driver.refresh()
                visible("screen-welcome")
                wait.until(lambda d: d.execute_script("return document.readyState") == "complete")
                time.sleep(2)
                visible("name").find_element(By.TAG_NAME, "textarea").send_keys("browser participant")
                click("start")
                visible("screen-chat")
                wait.until(lambda d: "Welcome back" in status_text() and "Model 2 of 3" in status_text())
                assert driver.find_element(By.ID, "chat").text == chat_before
            for _ in range(10):
                if "answered with a box" in status_text():
                    break
                before = status_text()
                box = visible("answer").find_element(By.TAG_NAME, "textarea")
                box.send_keys("the one on the left")
                click("send")
                wait.until(lambda d, b=before: status_text() != b)
            assert "answered with a box" in status_text()
            if slot == 0:
                driver.save_screenshot(str(shots / "hri_3_box.png"))
            click("next")
        visible("screen-rank")
        for k, label in zip((1, 2, 3), ("best", "middle", "worst"), strict=True):
            radio = driver.find_element(By.ID, f"rank-{k}")
            radio.find_element(By.CSS_SELECTOR, f"input[value='{label}']").click()
        driver.save_screenshot(str(shots / "hri_4_rank.png"))
        click("submit-ranking")
        visible("screen-done")
        driver.save_screenshot(str(shots / "hri_5_done.png"))
    finally:
        driver.quit()
        demo.close()

    conn = sqlite3.connect(db_path)
    (pid, order, finished, resumes), = conn.execute("SELECT id, model_order, finished, resumes FROM participants"
                                                    ).fetchall()
    assert finished is not None and resumes == 1
    assert conn.execute("SELECT COUNT(*) FROM turns WHERE kind='request'").fetchone()[0] == 3
    assert conn.execute("SELECT COUNT(*) FROM outcomes WHERE participant_id=?", (pid,)).fetchone()[0] == 3
    ranks = conn.execute("SELECT model, label, rank FROM rankings ORDER BY slot").fetchall()
    assert ranks == [(m, lab, r) for m, lab, r in zip(json.loads(order), ("best", "middle", "worst"), (1., 2., 3.),
                                                       strict=True)]
    assert conn.execute("SELECT COUNT(*) FROM turns WHERE kind='box'").fetchone()[0] == 3
    if os.environ.get("SINVIG_SAVE_SCREENSHOTS"):  # refresh docs/screenshots/ (the committed ones)
        os.makedirs(SHOTS, exist_ok=True)
        for f in shots.iterdir():
            shutil.copy(f, os.path.join(SHOTS, f.name))
    assert len(list(shots.iterdir())) == 5
