"""The HTTP service over real HTTP on loopback, on the tiny checkpoint: a session's actions are the
agent's own (question, box, correction), concurrent sessions are answered in shared batches with the
same results, one-shot grounding and its correction, every kind of bad input gets its 4xx and the
server goes on, the API key, no compile after the warm-up, the command line (startup error;
random weights of a config, the path launch/serve_huge.sh takes, in worker processes), and a worker
process's answers, restart after a crash and bound on a hang."""

import concurrent.futures
import io
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request

import jax
import numpy as np
import pytest
from PIL import Image

from sinvig_jax.agent import CORRECTION_QUESTION, Agent, prepare_image
from sinvig_jax.client import Client, ServiceError
from sinvig_jax.serve.app import Limits, create_app
from sinvig_jax.serve.batcher import Batcher, Query
from sinvig_jax.serve.server import ServerThread

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REQUEST = "give me the red cup"
LIMITS = Limits(max_image_bytes=150_000, max_image_pixels=300 * 300, max_text_chars=80, max_dialogue_turns=6,
                session_ttl_s=60.0, request_timeout_s=60.0)


def noise_image(w: int, h: int, seed: int = 0) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8))


def png(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def agent(tiny_checkpoint):
    return Agent.load(tiny_checkpoint, max_batch=4, enc_buckets=(96,))  # one text bucket: fewer compiles


@pytest.fixture(scope="module")
def batcher(agent):
    b = Batcher(agent, max_batch=4, max_wait_ms=50, warmup="all", workers=2).start()  # as the CLI's default
    assert b.ready.wait(300), b.error
    yield b
    b.stop()


@pytest.fixture(scope="module")
def server(batcher):
    with ServerThread(create_app(batcher, LIMITS)) as srv:
        yield srv


@pytest.fixture()
def client(server):
    c = Client(server.url, timeout=60)
    yield c
    c.close()


def _same_action(reply, expected, image=None):
    """A service reply matches an AgentReply (or a box) of the agent called directly."""
    if isinstance(expected, np.ndarray):
        assert reply.action.kind == "box"
        np.testing.assert_allclose(reply.action.box, expected, atol=0.02)
        return
    assert reply.action.kind == expected.kind
    assert reply.action.p_yes == pytest.approx(expected.p_yes, abs=1e-4)
    if expected.kind == "question":
        assert reply.action.question == expected.text
    else:
        np.testing.assert_allclose(reply.action.box, expected.box, atol=0.02)


def test_session_follows_the_agent(client, agent):
    image = noise_image(40, 28, seed=1)
    s = client.start(png(image), REQUEST)
    assert s.reply.image_size == (40, 28) and s.reply.batch_size >= 1
    assert {"total", "queue", "model"} <= set(s.reply.latency_ms)
    turns = []
    _same_action(s.reply, agent.step(image, REQUEST, turns))
    answers = iter(["the red one", "the one on the left", "yes", "no", "the big one"])
    while s.action.kind == "question":  # the tiny config caps the dialogue at max_turns=2 questions
        turns.append((s.action.question, next(answers)))
        s.answer(turns[-1][1])
        assert s.turns == turns
        _same_action(s.reply, agent.step(image, REQUEST, turns))
    assert len(turns) <= agent.max_turns
    assert s.action.stopped_by in ("predictor", "cap")
    box = np.asarray(s.action.box)
    assert np.all(box >= 0) and box[2] <= 40 and box[3] <= 28

    corrected = s.answer("no, the one further right")  # after a box: online correction
    assert corrected.action.kind == "box" and corrected.action.stopped_by == "correction"
    assert corrected.turns[-1] == (CORRECTION_QUESTION, "no, the one further right")
    _same_action(corrected, agent.correct(image, REQUEST, turns, box, "no, the one further right").box)

    state = client.session(s.id)
    assert state.turns == corrected.turns and state.action == corrected.action
    s.close()
    with pytest.raises(ServiceError) as e:
        s.answer("still there?")
    assert e.value.status == 404 and e.value.code == "unknown_session"


def test_concurrent_sessions_share_batches(client, agent, batcher):
    images = [noise_image(24 + 4 * k, 20 + 2 * k, seed=10 + k) for k in range(8)]
    requests = [f"give me the {c} cup" for c in ("red", "blue", "green", "yellow")] * 2
    before = sum(batcher.batch_sizes[k] for k in range(2, 5))
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        sessions = list(pool.map(lambda k: client.start(png(images[k]), requests[k]), range(8)))
    for k, s in enumerate(sessions):
        _same_action(s.reply, agent.step(images[k], requests[k]))
    assert max(s.reply.batch_size for s in sessions) > 1  # gathered, not one by one
    assert sum(batcher.batch_sizes[k] for k in range(2, 5)) > before
    assert batcher.max_batch == 4 and max(s.reply.batch_size for s in sessions) <= 4
    for s in sessions:
        s.close()


def test_split_role_calls_answer_as_one_by_one(agent, batcher):
    """With costs that make two small calls cheaper than one padded call, a batch's role calls are
    split (3 rows as 2 + 1, not 4), and every query still gets the agent's own action."""
    assert set(batcher.costs) == {"image", "stop", "ask", "ground"}  # measured by the fixture's warm-up
    with ServerThread(create_app(batcher, LIMITS)) as srv:
        info = json.loads(urllib.request.urlopen(srv.url + "/v1/info", timeout=30).read())["batching"]
    assert info["workers"] == 2 and info["worker_kind"] == "thread" and info["split"]
    assert set(info["call_ms"]["stop"]) == {"1", "2", "4"}
    costs = {1: 1.0, 2: 1.5, 4: 10.0}
    timings = {(r, b, 96): c for r in ("image", "stop", "ask", "ground") for b, c in costs.items()}
    split = Batcher(agent, max_batch=4, warmup="none", timings=timings)
    assert split.plan(3, "stop") == (2, 1) and split.plan(4, "ground") == (2, 2)
    assert Batcher(agent, max_batch=4, warmup="none", timings=timings, split=False).plan(3, "stop") == (4,)
    assert Batcher(agent, max_batch=4, warmup="none").plan(3, "stop") == (4,)  # no timings: pad
    images = [noise_image(30, 24, seed=60 + k) for k in range(3)]
    turns = [(), (("is it the red one?", "yes"),), (("is it on the left?", "no"),)]
    queries = [Query("step", prepare_image(im), REQUEST, t) for im, t in zip(images, turns, strict=True)]
    for q, (kind, question, box, p_yes, _, feats) in zip(queries, split._actions(queries), strict=True):
        want = agent.step(q.image, REQUEST, q.turns)
        assert kind == want.kind and p_yes == pytest.approx(want.p_yes, abs=1e-4) and feats is not None
        if kind == "question":
            assert question == want.text
        else:
            np.testing.assert_allclose(box, want.box, atol=0.02)


def test_one_shot_ground_and_correction(client, agent):
    image = noise_image(33, 45, seed=3)
    turns = [("is it the big one?", "yes")]
    reply = client.ground(png(image), REQUEST, turns)
    assert reply.action.kind == "box" and reply.action.stopped_by == "request"
    _same_action(reply, agent.ground(image, REQUEST, turns))
    assert reply.action.p_yes == pytest.approx(agent.stop(image, REQUEST, turns)[1], abs=1e-4)
    fixed = client.ground(png(image), REQUEST, turns, correction="the other one", previous_box=reply.action.box)
    assert fixed.turns == [*turns, (CORRECTION_QUESTION, "the other one")] and fixed.action.stopped_by == "correction"
    _same_action(fixed, agent.correct(image, REQUEST, turns, reply.action.box, "the other one").box)


def _post(url, path, body: bytes, content_type="application/json", headers=None):
    import http.client
    import urllib.parse

    u = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
    conn.request("POST", path, body=body, headers={"Content-Type": content_type, **(headers or {})})
    resp = conn.getresponse()
    out = resp.status, json.loads(resp.read() or b"{}")
    conn.close()
    return out


def test_bad_inputs_get_4xx_and_the_server_goes_on(client, server):
    ok = png(noise_image(30, 30))
    cases = {
        "not an image": (client.ground, (b"this is not a png", REQUEST), 422, "not_an_image"),
        "huge image bytes": (client.ground, (os.urandom(200_000), REQUEST), 413, "image_too_large"),
        "too many pixels": (client.ground, (png(Image.new("RGB", (400, 400))), REQUEST), 413, "image_too_large"),
        "empty request": (client.ground, (ok, "   "), 422, "empty_text"),
        "overlong request": (client.ground, (ok, "cup " * 40), 422, "text_too_long"),
        "tiny image": (client.ground, (png(noise_image(4, 4)), REQUEST), 422, "not_an_image"),
        "box outside": (lambda *a: client.ground(*a, correction="left", previous_box=(0, 0, 50, 10)), (ok, REQUEST),
                        422, "box_outside_image"),
        "bad turns": (lambda *a: client.ground(*a, turns=[("only a question",)]), (ok, REQUEST), 422, "bad_turns"),
        "too many turns": (lambda *a: client.ground(*a, turns=[("q?", "a")] * 7), (ok, REQUEST), 422,
                           "too_many_turns"),
        "unknown session": (lambda: client.session("nope"), (), 404, "unknown_session"),
    }
    for name, (fn, args, status, code) in cases.items():
        with pytest.raises(ServiceError) as e:
            fn(*args)
        assert (e.value.status, e.value.code) == (status, code), name
        assert e.value.message, name
    for body, code in [(b"{not json", "bad_json"), (b"[1, 2]", "bad_json"), (b'{"request": "cup"}', "missing_field"),
                       (b'{"image": "%%%", "request": "cup"}', "not_an_image")]:
        status, out = _post(server.url, "/v1/ground", body)
        assert status in (400, 422) and out["error"]["code"] == code, (body, out)
    status, out = _post(server.url, "/v1/ground", b"x" * (LIMITS.max_body_bytes + 1))
    assert status == 413 and out["error"]["code"] == "body_too_large"
    s = client.start(ok, REQUEST)
    with pytest.raises(ServiceError) as e:
        s.answer("")
    assert e.value.status == 422
    status, out = _post(server.url, f"/v1/sessions/{s.id}/answer", b"{}")
    assert status == 400 and out["error"]["code"] == "missing_field"
    s.close()

    # multipart/form-data (curl -F) works as well as JSON
    boundary = "b0undary"
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="request"\r\n\r\n{REQUEST}\r\n'.encode(),
             f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n'
             "Content-Type: image/png\r\n\r\n".encode() + ok + b"\r\n", f"--{boundary}--\r\n".encode()]
    status, out = _post(server.url, "/v1/sessions", b"".join(parts), f"multipart/form-data; boundary={boundary}")
    assert status == 200 and out["action"]["kind"] in ("question", "box"), out
    assert client.health() == {"status": "ok"} and client.ready()
    text = urllib.request.urlopen(server.url + "/metrics", timeout=30).read().decode()
    assert 'sinvig_requests_total{route="ground",status="422"}' in text and "sinvig_batch_size_count" in text


def test_api_key(batcher):
    with ServerThread(create_app(batcher, LIMITS, api_key="s3cret")) as srv:
        image = png(noise_image(20, 20))
        with pytest.raises(ServiceError) as e:
            Client(srv.url).ground(image, REQUEST)
        assert e.value.status == 401
        with pytest.raises(ServiceError):
            Client(srv.url, api_key="wrong").ground(image, REQUEST)
        assert Client(srv.url, api_key="s3cret").ground(image, REQUEST).action.kind == "box"
        assert Client(srv.url).health()["status"] == "ok"  # health needs no key


def test_no_compile_after_warm_up(client):
    """The warm-up compiled every shape the service uses: dialogues at batch sizes 1..4 compile nothing."""
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: compiles.append(event) if "backend_compile" in event else None)
    images = [png(noise_image(26, 22, seed=40 + k)) for k in range(4)]
    for n in (1, 3, 4, 2):
        with concurrent.futures.ThreadPoolExecutor(n) as pool:
            sessions = list(pool.map(lambda k: client.start(images[k], REQUEST), range(n)))
            for s in sessions:
                if s.action.kind == "question":
                    s.answer("the left one")
                else:
                    s.answer("no, the other one")
    assert compiles == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_missing_checkpoint_is_one_error_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sinvig_jax.serve", "--checkpoint", str(tmp_path / "nope")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: checkpoint {str(tmp_path / 'nope')!r} does not exist"]


def test_cli_serves_random_weights_of_a_config(tmp_path, tokenizer):
    """`--random_config` (launch/serve_huge.sh's path) on a tiny config: ready, one session, stopped."""
    config = tmp_path / "tiny_serve.py"
    config.write_text("from tests.conftest import tiny_inference_config\n\n\ndef get_config(arg=None):\n"
                      f"    return tiny_inference_config({str(tokenizer.path)!r}, {tokenizer.vocab_size})\n")
    port = _free_port()
    cmd = [sys.executable, "-m", "sinvig_jax.serve", "--random_config", str(config), "--port", str(port),
           "--batch_buckets", "1,2", "--text_buckets", "48,96", "--warmup", "none",
           "--log_level", "warning"]
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        c = Client(f"http://127.0.0.1:{port}")
        deadline = time.monotonic() + 240
        while not c.ready():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        info = c.info()
        assert info["model"] == "random0" and info["batching"]["max_batch"] == 2
        assert info["batching"]["batch_buckets"] == [1, 2] and info["batching"]["text_buckets"] == [48, 96]
        assert info["batching"]["worker_kind"] == "process"  # the default on the CPU backend
        s = c.start(png(noise_image(32, 24)), REQUEST)
        assert s.action.kind in ("question", "box") and 0 <= s.action.p_yes <= 1
        s.close()
    finally:
        proc.terminate()
        proc.wait(30)


def test_worker_processes_answer_as_the_agent_and_restart_after_a_crash(tiny_checkpoint, agent):
    """`processes=1`: a spawned worker process (pinned to a core) answers as the agent does, also for
    a query that brings its image's feature row instead of pixels; killed, it is started again and the
    next query is answered by the new one; hung (SIGSTOP), it is killed after `batch_timeout_s`."""
    import functools
    import signal

    with pytest.raises(ValueError, match="agent_factory"):
        Batcher(agent, max_batch=4, processes=1)
    factory = functools.partial(Agent.load, tiny_checkpoint, max_batch=4, enc_buckets=(96,))
    b = Batcher(agent, max_batch=4, max_wait_ms=50, warmup="single", processes=1, agent_factory=factory).start()
    try:
        deadline = time.monotonic() + 300
        while not b.ready.wait(0.5) and b.error is None:
            assert time.monotonic() < deadline
        assert b.error is None, b.error
        assert b.workers == 1 and b.warmup_result["processes"] == 1
        images = [noise_image(30 + 3 * k, 26, seed=70 + k) for k in range(3)]
        turns = [(), (("is it the red one?", "yes"),), ()]
        futures = [b.submit_future(Query("step", prepare_image(im), REQUEST, t))
                   for im, t in zip(images, turns, strict=True)]
        actions = [f.result(120) for f in futures]
        for im, t, a in zip(images, turns, actions, strict=True):
            want = agent.step(im, REQUEST, t)
            assert a.kind == want.kind and a.p_yes == pytest.approx(want.p_yes, abs=1e-4)
            if a.kind == "question":
                assert a.question == want.text
            else:
                np.testing.assert_allclose(a.box, want.box, atol=0.02)
        again = b.submit_future(Query("ground", prepare_image(images[0]), REQUEST, (), actions[0].features))
        np.testing.assert_allclose(again.result(120).box, agent.ground(images[0], REQUEST), atol=0.02)

        pid = b._procs[0].process.pid
        os.kill(pid, signal.SIGKILL)
        b._procs[0].process.join(30)
        after = b.submit_future(Query("step", prepare_image(images[1]), REQUEST, turns[1])).result(300)
        assert after.kind == actions[1].kind and after.p_yes == pytest.approx(actions[1].p_yes, abs=1e-4)
        assert b._procs[0].process.pid != pid and b.error is None

        b.batch_timeout_s = 2.0  # a hung worker (stopped): killed after the bound, the next query restarts it
        pid = b._procs[0].process.pid
        os.kill(pid, signal.SIGSTOP)
        with pytest.raises(RuntimeError, match="did not answer"):
            b.submit_future(Query("step", prepare_image(images[2]), REQUEST)).result(120)
        b.batch_timeout_s = 300.0
        assert b.submit_future(Query("step", prepare_image(images[2]), REQUEST)).result(300).kind == actions[2].kind
        assert b._procs[0].process.pid != pid and b.error is None
    finally:
        b.stop()
