"""A Python client of `python -m sinvig_jax.serve` (standard library only: a robot needs no extra deps).

    from sinvig_jax.client import Client

    client = Client("http://127.0.0.1:8000")          # api_key="..." if the server wants one
    client.wait_ready()
    s = client.start("scene.png", "give me the cup")    # a Session; s.action is the agent's first action
    while s.action.kind == "question":
        s.answer(input(s.action.question + " "))        # the human's answer -> the next action
    x0, y0, x1, y1 = s.action.box                       # pixels of the original image
    s.answer("no, the one on the left")                 # online correction: grounds again
    s.close()

    reply = client.ground(image, "the red cup", turns=[("which one?", "the big one")])   # one shot

Images: a file path, PNG/JPEG bytes, a PIL image or an HxWx3 uint8 array. Errors come back as
`ServiceError` with the server's status, code and message. A Client keeps one keep-alive connection
per thread, so one Client may be shared by threads.
"""

from __future__ import annotations

import base64
import dataclasses
import http.client
import io
import json
import os
import threading
import time
import urllib.parse
from collections.abc import Sequence
from typing import Any


class ServiceError(RuntimeError):
    """An error reply of the service (status 4xx/5xx), or no reply at all (status 0)."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


@dataclasses.dataclass(frozen=True)
class Action:
    """The agent's action: a question, or a box (pixel xyxy) with the stop predictor's p_yes."""

    kind: str  # 'question' | 'box'
    question: str | None
    box: tuple[float, float, float, float] | None
    p_yes: float
    stopped_by: str | None

    @classmethod
    def from_json(cls, d: dict) -> Action:
        box = d.get("box")
        return cls(d["kind"], d.get("question"), tuple(box) if box is not None else None, float(d["p_yes"]),
                   d.get("stopped_by"))


@dataclasses.dataclass(frozen=True)
class Reply:
    """One reply of the service: the action, the dialogue it answers, latencies (ms) and batch size."""

    action: Action
    turns: list[tuple[str, str]]
    image_size: tuple[int, int]
    latency_ms: dict[str, float]
    batch_size: int
    raw: dict

    @classmethod
    def from_json(cls, d: dict) -> Reply:
        return cls(Action.from_json(d["action"]), [tuple(t) for t in d.get("turns", [])], tuple(d["image_size"]),
                   d.get("latency_ms", {}), int(d.get("batch_size", 0)), d)


def image_bytes(image: Any) -> bytes:
    """PNG/JPEG bytes of a path, bytes, PIL image or uint8 array."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        return bytes(image)
    if isinstance(image, (str, os.PathLike)):
        with open(image, "rb") as f:
            return f.read()
    from PIL import Image

    if not isinstance(image, Image.Image):
        import numpy as np

        image = Image.fromarray(np.asarray(image))
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return buf.getvalue()


class Client:
    def __init__(self, url: str = "http://127.0.0.1:8000", *, api_key: str | None = None, timeout: float = 60.0):
        u = urllib.parse.urlsplit(url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"url must be http(s)://host:port, got {url!r}")
        self.url, self.api_key, self.timeout = url.rstrip("/"), api_key, timeout
        self._scheme, self._host = u.scheme, u.hostname
        self._port = u.port or (443 if u.scheme == "https" else 80)
        self._local = threading.local()

    # -- transport -------------------------------------------------------------------------------------
    def _connection(self) -> http.client.HTTPConnection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            cls = http.client.HTTPSConnection if self._scheme == "https" else http.client.HTTPConnection
            conn = self._local.conn = cls(self._host, self._port, timeout=self.timeout)
        return conn

    def close(self) -> None:
        """Closes this thread's connection (others close when their threads end)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None

    def request(self, method: str, path: str, body: dict | None = None) -> dict:
        """One JSON request; the decoded JSON reply, or ServiceError."""
        data = json.dumps(body).encode() if body is not None else None
        headers = {"Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = "application/json"
        if self.api_key:
            headers["X-API-Key"] = self.api_key
        for attempt in (0, 1):  # a kept-alive connection the server has closed is reopened once
            conn = self._connection()
            reused = conn.sock is not None
            try:
                conn.request(method, path, body=data, headers=headers)
                resp = conn.getresponse()
                raw = resp.read()
                break
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError) as e:
                self.close()
                if attempt or not reused:
                    raise ServiceError(0, "connection", f"{method} {self.url}{path}: {e}") from e
            except OSError as e:
                self.close()
                raise ServiceError(0, "connection", f"{method} {self.url}{path}: {e}") from e
        try:
            out = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            out = {"error": {"code": "not_json", "message": raw[:200].decode("utf-8", "replace")}}
        if resp.status >= 400:
            err = out.get("error", {}) if isinstance(out, dict) else {}
            raise ServiceError(resp.status, err.get("code", "http_error"), err.get("message", str(out)))
        return out

    # -- service -----------------------------------------------------------------------------------------
    def health(self) -> dict:
        return self.request("GET", "/healthz")

    def ready(self) -> bool:
        try:
            self.request("GET", "/readyz")
            return True
        except ServiceError as e:
            if e.status in (0, 503):
                return False
            raise

    def wait_ready(self, timeout: float = 600.0, poll_s: float = 0.2) -> None:
        """Returns once /readyz says ready (the model is warm); TimeoutError after `timeout` s."""
        deadline = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.url} not ready after {timeout:g} s")
            time.sleep(poll_s)

    def info(self) -> dict:
        return self.request("GET", "/v1/info")

    def start(self, image: Any, request: str) -> Session:
        """A new session: uploads the image once; its first action is `session.action`."""
        d = self.request("POST", "/v1/sessions", {"image": base64.b64encode(image_bytes(image)).decode(),
                                                  "request": request})
        return Session(self, d["session_id"], Reply.from_json(d))

    def session(self, session_id: str) -> Session:
        """An existing session by id (e.g. from another process)."""
        d = self.request("GET", f"/v1/sessions/{session_id}")
        return Session(self, session_id, Reply.from_json(d) if d.get("action") else None)

    def ground(self, image: Any, request: str, turns: Sequence[tuple[str, str]] = (), *,
               correction: str | None = None, previous_box: Sequence[float] | None = None) -> Reply:
        """One-shot grounding: the box for image + request + dialogue (+ a correction of previous_box)."""
        body: dict[str, Any] = {"image": base64.b64encode(image_bytes(image)).decode(), "request": request,
                                "turns": [list(t) for t in turns]}
        if correction is not None:
            body["correction"] = correction
        if previous_box is not None:
            body["previous_box"] = [float(v) for v in previous_box]
        return Reply.from_json(self.request("POST", "/v1/ground", body))


class Session:
    """A dialogue with the agent on one image (see the module docstring)."""

    def __init__(self, client: Client, session_id: str, reply: Reply | None):
        self.client, self.id, self.reply = client, session_id, reply

    @property
    def action(self) -> Action:
        return self.reply.action

    @property
    def turns(self) -> list[tuple[str, str]]:
        return self.reply.turns

    def answer(self, text: str) -> Reply:
        """The human's answer to the question (or, after a box, a correction); returns the next reply."""
        self.reply = Reply.from_json(self.client.request("POST", f"/v1/sessions/{self.id}/answer", {"text": text}))
        return self.reply

    def close(self) -> None:
        self.client.request("DELETE", f"/v1/sessions/{self.id}")

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.close()
        except ServiceError:
            pass
