"""The HRI study app: the ranking rules with ties, one whole study through the Study logic into SQLite
and its export (mean rank, win rates, success), and the same study in a real headless Chromium
(Debian's, driven by Selenium) against the Gradio app on loopback, with a screenshot of each screen
(marked slow: apt-get install -y chromium chromium-driver; pip install -e ".[test,demo]";
python -m pytest -m slow tests/test_hri_app.py)."""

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
from sinvig_jax.hri_app import Study, StudyDB, Task, export, ranks_of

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
    summary = {r["model"]: r for r in json.load(open(files["summary_json"]))}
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


# -- in a real browser -------------------------------------------------------------------------------
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # 37-46 s on the 2 shared cores (Gradio, Chromium and nine model turns)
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
    (pid, order, finished), = conn.execute("SELECT id, model_order, finished FROM participants").fetchall()
    assert finished is not None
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
