"""The HTTP API (FastAPI) over a Batcher: sessions, one-shot grounding, health, metrics.

Routes (OpenAPI page at /docs, schema at /openapi.json):
  POST   /v1/sessions               image + request -> session id and the agent's first action
  GET    /v1/sessions/{id}          the dialogue so far and the last action
  POST   /v1/sessions/{id}/answer   the human's answer (after a question) or correction (after a box)
                                     -> the next action
  DELETE /v1/sessions/{id}          ends the session
  POST   /v1/ground                 image + request + dialogue (+ an optional correction) -> box
  GET    /healthz                   the process is up        GET /readyz   the model is warm (else 503)
  GET    /v1/info                   model, decoding and batching settings, limits
  GET    /metrics                   Prometheus text: requests, latencies, batch sizes, queue, sessions

An action is {"kind": "question", "question": ...} or {"kind": "box", "box": [x0, y0, x1, y1],
"stopped_by": ...} (pixels of the original image), both with "p_yes", the stop predictor's confidence
that the dialogue is clear. Bodies are JSON (the image base64 in "image") or multipart/form-data (the
image a file field "image"; "turns" and "previous_box" JSON strings). Every reply carries its latency
(total, queue wait and model time) and the size of the batch it was answered in.

Errors are JSON {"error": {"status", "code", "message"}}: 400 malformed body, 401 missing or wrong API
key, 404 unknown or expired session, 409 the session is answering already, 413 body, image bytes or
pixels over the limits, 422 not an image, empty or overlong text, too many turns, a box outside the
image, 503 overloaded or not warm, 504 no answer within request_timeout_s. None takes the server down.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import collections
import contextlib
import dataclasses
import hmac
import io
import json
import logging
import math
import secrets
import time
from typing import Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from PIL import Image
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from sinvig_jax import tokenizer as tk
from sinvig_jax.agent import CORRECTION_QUESTION, MAX_HISTORY_TURNS, AgentInputError, PreparedImage, prepare_image
from sinvig_jax.serve.batcher import Action, Batcher, Overloaded, Query

log = logging.getLogger(__name__)

API_KEY_HEADER = "X-API-Key"


@dataclasses.dataclass
class Limits:
    """What one request may hold and how long things live; every field is a `serve` flag."""

    max_body_bytes: int = 16 << 20  # a whole request body
    max_image_bytes: int = 12 << 20  # the encoded image
    max_image_pixels: int = 4096 * 4096  # width x height, checked before decoding
    max_text_chars: int = 1000  # a request, answer or correction
    max_dialogue_turns: int = MAX_HISTORY_TURNS  # (question, answer) pairs in a dialogue, corrections included
    max_sessions: int = 4096  # open sessions; a new one beyond gets 503
    session_ttl_s: float = 900.0  # a session idle this long expires
    request_timeout_s: float = 60.0  # a query not answered by then gets 504


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


def _error_response(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"status": status, "code": code, "message": message}}, status_code=status)


# --------------------------------------------------------------------------------------------------
# Schemas (for the OpenAPI page; bodies are parsed by hand so JSON and multipart share one route)
# --------------------------------------------------------------------------------------------------
class SessionStart(BaseModel):
    image: str = Field(description="PNG/JPEG bytes, base64 (a data: URL prefix is accepted)")
    request: str = Field(description="the human's initial request, e.g. 'give me the cup'")


class Answer(BaseModel):
    text: str = Field(description="the answer to the agent's question, or after a box a correction")


class GroundRequest(BaseModel):
    image: str = Field(description="PNG/JPEG bytes, base64")
    request: str
    turns: list[tuple[str, str]] = Field(default=[], description="(question, answer) pairs so far")
    correction: str | None = Field(default=None, description="text said after previous_box (online correction)")
    previous_box: list[float] | None = Field(default=None, description="the box being corrected, pixel xyxy")


class ActionOut(BaseModel):
    kind: str = Field(description="'question' or 'box'")
    question: str | None = None
    box: list[float] | None = Field(default=None, description="pixel x0, y0, x1, y1 of the original image")
    p_yes: float = Field(description="stop predictor: p(the dialogue is clear)")
    stopped_by: str | None = Field(default=None, description="predictor | cap | correction | request")


class Latency(BaseModel):
    total: float
    queue: float
    model: float


class GroundReply(BaseModel):
    action: ActionOut
    turns: list[tuple[str, str]]
    image_size: tuple[int, int]
    latency_ms: Latency
    batch_size: int
    model: str


class SessionReply(GroundReply):
    """A session's reply: the one-shot reply's fields, and the session's id, request and expiry."""

    session_id: str
    request: str
    expires_in_s: float


def _body_doc(model: type[BaseModel], form: dict[str, Any]) -> dict:
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": model.model_json_schema()},
        "multipart/form-data": {"schema": {"type": "object", "properties": form, "required": ["image", "request"]}}}}}


_FORM_IMAGE = {"image": {"type": "string", "format": "binary"}, "request": {"type": "string"}}


# --------------------------------------------------------------------------------------------------
# Sessions and metrics
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass(eq=False)
class Session:
    id: str
    image: PreparedImage
    request: str
    turns: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    features: np.ndarray | None = None
    last: dict | None = None  # the last action (JSON form)
    pending_question: str | None = None
    last_box: np.ndarray | None = None
    last_used: float = dataclasses.field(default_factory=time.monotonic)
    busy: bool = False


LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    """Counters and latency histograms in Prometheus' text format (no client library needed)."""

    def __init__(self):
        self.requests: collections.Counter[tuple[str, int]] = collections.Counter()
        self.latency: dict[str, list[int]] = collections.defaultdict(lambda: [0] * (len(LATENCY_BUCKETS_S) + 1))
        self.latency_sum: collections.Counter[str] = collections.Counter()
        self.sessions_started = 0
        self.sessions_expired = 0

    def observe(self, route: str, status: int, seconds: float) -> None:
        self.requests[route, status] += 1
        k = next((i for i, b in enumerate(LATENCY_BUCKETS_S) if seconds <= b), len(LATENCY_BUCKETS_S))
        self.latency[route][k] += 1
        self.latency_sum[route] += seconds

    def render(self, batcher: Batcher, open_sessions: int) -> str:
        lines = ["# TYPE sinvig_requests_total counter"]
        for (route, status), n in sorted(self.requests.items()):
            lines.append(f'sinvig_requests_total{{route="{route}",status="{status}"}} {n}')
        lines.append("# TYPE sinvig_request_seconds histogram")
        for route, counts in sorted(self.latency.items()):
            cum = 0
            for b, c in zip((*LATENCY_BUCKETS_S, math.inf), counts, strict=True):
                cum += c
                le = "+Inf" if b == math.inf else f"{b:g}"
                lines.append(f'sinvig_request_seconds_bucket{{route="{route}",le="{le}"}} {cum}')
            lines.append(f'sinvig_request_seconds_sum{{route="{route}"}} {self.latency_sum[route]:.6f}')
            lines.append(f'sinvig_request_seconds_count{{route="{route}"}} {cum}')
        lines += ["# TYPE sinvig_batch_size histogram"]
        sizes = sorted(batcher.batch_sizes.items())
        cum = 0
        for size, c in sizes:
            cum += c
            lines.append(f'sinvig_batch_size_bucket{{le="{size}"}} {cum}')
        lines.append(f'sinvig_batch_size_bucket{{le="+Inf"}} {cum}')
        lines.append(f"sinvig_batch_size_sum {sum(s * c for s, c in sizes)}")
        lines.append(f"sinvig_batch_size_count {cum}")
        lines += [f"sinvig_model_seconds_total {batcher.model_seconds:.6f}",
                  f"sinvig_queries_total {batcher.queries}", f"sinvig_queries_failed_total {batcher.failed}",
                  f"sinvig_queue_depth {batcher.pending}", f"sinvig_sessions_open {open_sessions}",
                  f"sinvig_sessions_started_total {self.sessions_started}",
                  f"sinvig_sessions_expired_total {self.sessions_expired}",
                  f"sinvig_ready {int(batcher.ready.is_set())}"]
        return "\n".join(lines) + "\n"


class _Guard:
    """ASGI middleware: the body-size limit (before and while reading), the API key on /v1/ routes,
    and per-route request counts and latencies."""

    def __init__(self, app, *, limits: Limits, api_key: str | None, metrics: Metrics):
        self.app, self.limits, self.api_key, self.metrics = app, limits, api_key, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = {"code": 500}
        path = scope.get("path", "")

        async def send_status(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
            if self.api_key is not None and path.startswith("/v1/"):
                given = headers.get(API_KEY_HEADER.lower()) or headers.get("authorization", "").removeprefix("Bearer ")
                if not hmac.compare_digest(given.encode(), self.api_key.encode()):
                    return await _error_response(401, "unauthorized", f"missing or wrong API key (header "
                                                 f"{API_KEY_HEADER})")(scope, receive, send_status)
            length = headers.get("content-length")
            limit = self.limits.max_body_bytes
            if length is not None and length.isdigit() and int(length) > limit:
                return await _error_response(413, "body_too_large", f"request body is {int(length)} bytes; at most "
                                             f"{limit} are accepted")(scope, receive, send_status)
            seen = 0

            async def receive_limited():
                nonlocal seen
                message = await receive()
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise ApiError(413, "body_too_large", f"request body exceeds {limit} bytes")
                return message

            await self.app(scope, receive_limited, send_status)
        finally:
            endpoint = scope.get("endpoint")
            self.metrics.observe(getattr(endpoint, "__name__", "unrouted"), status["code"], time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------------
# The app
# --------------------------------------------------------------------------------------------------
def create_app(batcher: Batcher, limits: Limits | None = None, *, api_key: str | None = None) -> FastAPI:
    """The FastAPI app over a started (or starting) Batcher; serve it with uvicorn."""
    limits = limits or Limits()
    agent = batcher.agent
    sessions: dict[str, Session] = {}
    metrics = Metrics()

    async def expire_loop():
        while True:
            await asyncio.sleep(max(0.5, min(30.0, limits.session_ttl_s / 4)))
            expire()

    def expire() -> None:
        now = time.monotonic()
        for sid in [s.id for s in sessions.values() if not s.busy and now - s.last_used > limits.session_ttl_s]:
            del sessions[sid]
            metrics.sessions_expired += 1

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        task = asyncio.create_task(expire_loop())
        yield
        task.cancel()

    app = FastAPI(title="SInViG agent", version="1", lifespan=lifespan,
                  description="Interactive visual grounding for robots: ask, answer, ground. See /v1/info.")
    app.add_middleware(_Guard, limits=limits, api_key=api_key, metrics=metrics)
    app.state.sessions, app.state.metrics, app.state.batcher, app.state.limits = sessions, metrics, batcher, limits

    @app.exception_handler(ApiError)
    async def _api_error(_request, e: ApiError):
        return _error_response(e.status, e.code, e.message)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request, e: RequestValidationError):
        return _error_response(400, "bad_request", "; ".join(str(x.get("msg", x)) for x in e.errors()) or str(e))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request, e: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return _error_response(e.status_code, code, str(e.detail))

    # -- parsing -----------------------------------------------------------------------------------
    def text(value: Any, what: str) -> str:
        if not isinstance(value, str):
            raise ApiError(422 if value is not None else 400, "bad_text" if value is not None else "missing_field",
                           f"{what} must be a string" if value is not None else f"missing field {what!r}")
        t = " ".join(value.split())
        if not t:
            raise ApiError(422, "empty_text", f"{what} is empty")
        if len(t) > limits.max_text_chars:
            raise ApiError(422, "text_too_long", f"{what} has {len(t)} characters; at most {limits.max_text_chars}")
        return t

    def turns_of(value: Any) -> list[tuple[str, str]]:
        if value in (None, ""):
            return []
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise ApiError(400, "bad_json", f"turns is not JSON ({e})") from e
        if not isinstance(value, list) or any(not isinstance(t, (list, tuple)) or len(t) != 2 for t in value):
            raise ApiError(422, "bad_turns", "turns must be a list of [question, answer] pairs")
        if len(value) > limits.max_dialogue_turns:
            raise ApiError(422, "too_many_turns", f"{len(value)} turns; at most {limits.max_dialogue_turns}")
        return [(text(q, f"question of turn {k}"), text(a, f"answer of turn {k}")) for k, (q, a) in enumerate(value)]

    def decode_image(data: bytes) -> PreparedImage:
        if not data:
            raise ApiError(422, "not_an_image", "image is empty")
        if len(data) > limits.max_image_bytes:
            raise ApiError(413, "image_too_large", f"image is {len(data)} bytes; at most {limits.max_image_bytes}")
        try:
            with Image.open(io.BytesIO(data)) as probe:  # reads the header only
                w, h = probe.size
        except Image.DecompressionBombError as e:
            raise ApiError(413, "image_too_large", str(e)) from e
        except Exception as e:  # noqa: BLE001 - PIL raises many types for bytes that are no image
            raise ApiError(422, "not_an_image", f"image does not decode as PNG/JPEG/... ({type(e).__name__})") from e
        if w * h > limits.max_image_pixels:
            raise ApiError(413, "image_too_large", f"image is {w}x{h} = {w * h} pixels; at most "
                           f"{limits.max_image_pixels}")
        try:
            image = prepare_image(data)
        except AgentInputError as e:
            raise ApiError(422, "not_an_image", str(e)) from e
        image.pixels(agent.image_size)  # the resize, here in a handler thread rather than in the model worker
        return image

    async def payload(request: Request, *, image: bool) -> dict[str, Any]:
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if kind == "multipart/form-data" or kind == "application/x-www-form-urlencoded":
            try:
                form = await request.form(max_files=2, max_fields=16, max_part_size=limits.max_image_bytes)
            except ApiError:
                raise
            except Exception as e:  # noqa: BLE001 - a malformed multipart body
                raise ApiError(400, "bad_form", f"malformed form body ({e})") from e
            fields: dict[str, Any] = {}
            for k, v in form.multi_items():
                fields[k] = await v.read() if hasattr(v, "read") else v
        else:
            raw = await request.body()
            try:
                fields = json.loads(raw) if raw else None
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise ApiError(400, "bad_json", f"body is not valid JSON ({e})") from e
            if not isinstance(fields, dict):
                raise ApiError(400, "bad_json", "body must be a JSON object (or multipart/form-data)")
            if image and isinstance(fields.get("image"), str):
                b64 = fields["image"]
                b64 = b64.split(",", 1)[1] if b64.startswith("data:") else b64
                try:
                    fields["image"] = base64.b64decode(b64, validate=True)
                except (binascii.Error, ValueError) as e:
                    raise ApiError(422, "not_an_image", f"image is not valid base64 ({e})") from e
        if image:
            data = fields.get("image")
            if data is None:
                raise ApiError(400, "missing_field", "missing field 'image'")
            if isinstance(data, str):
                data = data.encode("latin-1", "replace")
            fields["image"] = await run_in_threadpool(decode_image, bytes(data))
        return fields

    def box_of(value: Any, image: PreparedImage) -> np.ndarray:
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise ApiError(400, "bad_json", f"previous_box is not JSON ({e})") from e
        try:
            b = np.asarray(value, np.float64)
        except (TypeError, ValueError) as e:
            raise ApiError(422, "bad_box", "previous_box must be 4 numbers x0, y0, x1, y1") from e
        if b.shape != (4,) or not np.all(np.isfinite(b)):
            raise ApiError(422, "bad_box", "previous_box must be 4 finite numbers x0, y0, x1, y1")
        w, h = image.width, image.height
        if np.any(b < -1) or np.any(b > np.array([w, h, w, h]) + 1) or b[0] > b[2] or b[1] > b[3]:
            raise ApiError(422, "box_outside_image", f"previous_box {b.tolist()} is not a box inside the {w}x{h} "
                           "image")
        return b.astype(np.float32)

    async def run(q: Query, arrival=None) -> Action:
        if batcher.error is not None:
            raise ApiError(503, "not_ready", f"the model failed to warm up: {batcher.error}")
        try:
            return await batcher.submit(q, limits.request_timeout_s, arrival)
        except Overloaded as e:
            raise ApiError(503, "overloaded", str(e)) from e
        except TimeoutError as e:
            raise ApiError(504, "timeout", f"no answer within {limits.request_timeout_s:g} s") from e
        except (AgentInputError, tk.BoxError) as e:
            raise ApiError(422, "bad_input", str(e)) from e

    def action_json(a: Action, stopped_by: str | None = None) -> dict:
        if a.kind == "question":
            return {"kind": "question", "question": a.question, "p_yes": round(a.p_yes, 6)}
        return {"kind": "box", "box": [round(float(v), 2) for v in a.box], "p_yes": round(a.p_yes, 6),
                "stopped_by": stopped_by or a.stopped_by}

    def timing(t0: float, a: Action) -> dict:
        total = (time.perf_counter() - t0) * 1000
        return {"latency_ms": {"total": round(total, 3), "queue": round(a.queue_s * 1000, 3),
                               "model": round(a.model_s * 1000, 3)}, "batch_size": a.batch_size, "model": agent.name}

    def session_json(s: Session, t0: float | None = None, a: Action | None = None) -> dict:
        out = {"session_id": s.id, "action": s.last, "request": s.request, "turns": [list(t) for t in s.turns],
               "image_size": [s.image.width, s.image.height],
               "expires_in_s": round(limits.session_ttl_s - (time.monotonic() - s.last_used), 1)}
        if a is not None:
            out.update(timing(t0, a))
        return out

    def get_session(sid: str) -> Session:
        s = sessions.get(sid)
        if s is None or time.monotonic() - s.last_used > limits.session_ttl_s:
            raise ApiError(404, "unknown_session", f"unknown or expired session {sid!r}")
        return s

    async def act(s: Session, kind: str, turns: list[tuple[str, str]], stopped_by: str | None = None,
                  arrival=None) -> Action:
        """One action of session `s` on the dialogue `turns`; the session changes only if it succeeds."""
        s.busy = True
        try:
            a = await run(Query(kind, s.image, s.request, tuple(turns), s.features), arrival)
        finally:
            s.busy = False
            s.last_used = time.monotonic()
        s.features, s.turns = a.features, list(turns)
        s.last = action_json(a, stopped_by)
        s.pending_question = a.question if a.kind == "question" else None
        s.last_box = a.box if a.kind == "box" else None
        return a

    # -- routes ------------------------------------------------------------------------------------
    @app.get("/healthz", summary="Liveness: the process answers")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: the model is loaded and warm (503 until then)")
    async def readyz():
        if batcher.error is not None:
            return _error_response(503, "not_ready", f"warm-up failed: {batcher.error}")
        if not batcher.ready.is_set():
            return _error_response(503, "not_ready", "warming up (compiling the model's shapes)")
        return {"status": "ready", "warmup": batcher.warmup_result}

    @app.get("/v1/info", summary="Model, decoding and batching settings, limits")
    async def info():
        return {"model": agent.name, "image_size": agent.image_size, "beam_size": agent.beam_size,
                "stop_threshold": agent.stop_threshold, "max_questions": agent.max_turns,
                "max_question_len": agent.max_text_len,
                "batching": {"max_batch": batcher.max_batch, "max_wait_ms": batcher.max_wait_s * 1000,
                             "batch_buckets": list(batcher.warmup_batches()),
                             "text_buckets": list(agent.enc_buckets), "workers": batcher.workers,
                             "worker_kind": "process" if batcher.processes else "thread",
                             "split": batcher.split and bool(batcher.costs),
                             "call_ms": {role: {str(b): round(1000 * c, 3) for b, c in sorted(costs.items())}
                                         for role, costs in batcher.costs.items()}},
                "limits": dataclasses.asdict(limits), "api_key_required": api_key is not None,
                "correction_question": CORRECTION_QUESTION}

    @app.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse)
    async def metrics_text():
        return PlainTextResponse(metrics.render(batcher, len(sessions)))

    @app.post("/v1/sessions", summary="Start a session: image + request -> the agent's first action",
              responses={200: {"model": SessionReply}}, openapi_extra=_body_doc(SessionStart, _FORM_IMAGE))
    async def start_session(request: Request):
        t0 = time.perf_counter()
        with batcher.arriving() as arrival:
            fields = await payload(request, image=True)
            req = text(fields.get("request"), "request")
            if len(sessions) >= limits.max_sessions:
                expire()
                if len(sessions) >= limits.max_sessions:
                    raise ApiError(503, "too_many_sessions", f"{len(sessions)} sessions are open (max_sessions "
                                   f"{limits.max_sessions}); delete finished ones")
            s = Session(secrets.token_hex(12), fields["image"], req)
            a = await act(s, "step", [], arrival=arrival)
        sessions[s.id] = s
        metrics.sessions_started += 1
        return JSONResponse(session_json(s, t0, a))

    @app.get("/v1/sessions/{session_id}", summary="A session's dialogue and last action",
             responses={200: {"model": SessionReply}})
    async def get_session_route(session_id: str):
        return JSONResponse(session_json(get_session(session_id)))

    @app.post("/v1/sessions/{session_id}/answer", summary="The human's answer or correction -> the next action",
              responses={200: {"model": SessionReply}}, openapi_extra={"requestBody": {"required": True, "content": {
                  "application/json": {"schema": Answer.model_json_schema()}}}})
    async def answer(session_id: str, request: Request):
        t0 = time.perf_counter()
        s = get_session(session_id)
        with batcher.arriving() as arrival:
            fields = await payload(request, image=False)
            said = text(fields.get("text"), "text")
            if s.busy:
                raise ApiError(409, "session_busy", f"session {session_id!r} is answering an earlier request")
            if len(s.turns) >= limits.max_dialogue_turns:
                raise ApiError(422, "too_many_turns", f"the dialogue has {len(s.turns)} turns, the limit "
                               f"(max_dialogue_turns {limits.max_dialogue_turns}); start a new session")
            if s.pending_question is not None:  # the answer to the agent's question: the next step
                a = await act(s, "step", [*s.turns, (s.pending_question, said)], arrival=arrival)
            else:  # after a box: online correction, the agent grounds again
                a = await act(s, "ground", [*s.turns, (CORRECTION_QUESTION, said)], stopped_by="correction",
                              arrival=arrival)
        return JSONResponse(session_json(s, t0, a))

    @app.delete("/v1/sessions/{session_id}", summary="End a session")
    async def delete_session(session_id: str):
        s = get_session(session_id)
        del sessions[s.id]
        return {"deleted": s.id, "turns": len(s.turns)}

    @app.post("/v1/ground", summary="One-shot grounding: image + request + dialogue -> box",
              responses={200: {"model": GroundReply}},
              openapi_extra=_body_doc(GroundRequest, {**_FORM_IMAGE, "turns": {"type": "string"},
                                                      "correction": {"type": "string"},
                                                      "previous_box": {"type": "string"}}))
    async def ground(request: Request):
        t0 = time.perf_counter()
        with batcher.arriving() as arrival:
            fields = await payload(request, image=True)
            image, req = fields["image"], text(fields.get("request"), "request")
            turns = turns_of(fields.get("turns"))
            if fields.get("previous_box") not in (None, ""):
                box_of(fields["previous_box"], image)
            correction = fields.get("correction")
            if correction not in (None, ""):
                turns.append((CORRECTION_QUESTION, text(correction, "correction")))
                if len(turns) > limits.max_dialogue_turns:
                    raise ApiError(422, "too_many_turns", f"{len(turns)} turns with the correction; at most "
                                   f"{limits.max_dialogue_turns}")
            a = await run(Query("ground", image, req, tuple(turns)), arrival)
        out = {"action": action_json(a, "correction" if correction else None), "turns": [list(t) for t in turns],
               "image_size": [image.width, image.height], **timing(t0, a)}
        return JSONResponse(out)

    @app.get("/", include_in_schema=False)
    async def root():
        return Response(status_code=307, headers={"location": "/docs"})

    return app
