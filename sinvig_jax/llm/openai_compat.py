"""A client for OpenAI-compatible chat-completions servers (vLLM, llama.cpp's server, Ollama, hosted APIs).

    llm = OpenAICompatLLM("qwen2.5-7b", "http://127.0.0.1:8000/v1", max_concurrency=8)
    texts = llm.complete(prompts, max_tokens=200, temperature=0.7, seed=3)

Each prompt is one POST to `{base_url}/chat/completions`; a batch is sent `max_concurrency` at a time from a
thread pool and comes back in order. 429, 5xx, timeouts and dropped connections are retried with
exponential backoff and full jitter (honouring a Retry-After header); 400/401/403/404 and malformed replies
are not, since sending the same request again cannot fix them. Every failure is an `LLMError` that says
what went wrong and where: server down (naming the URL), key rejected (naming the variable it came from),
model not found, a refusal (`finish_reason == "content_filter"` or a `refusal` message), a reply without
choices/message/content or not JSON at all.

Images: a content part `{"type": "image", "image": <PNG or JPEG bytes>}` is sent as an OpenAI `image_url`
part holding a base64 data URL. Only the given URL is contacted: environment proxies are ignored.
"""

from __future__ import annotations

import base64
import concurrent.futures
import http.client
import json
import os
import random
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Sequence
from typing import Any

from sinvig_jax.llm.base import LLM, LLMError, Message, Prompt, as_messages

_RETRY_STATUS = frozenset({408, 409, 425, 429, 500, 502, 503, 504})


def image_data_url(image: bytes) -> str:
    """A base64 data URL for PNG or JPEG bytes (the formats every vision API takes)."""
    if not isinstance(image, bytes | bytearray | memoryview):
        raise ValueError(f"an image part needs PNG or JPEG bytes, got {type(image).__name__}")
    image = bytes(image)
    if image.startswith(b"\x89PNG\r\n\x1a\n"):
        mime = "image/png"
    elif image.startswith(b"\xff\xd8\xff"):
        mime = "image/jpeg"
    else:
        raise ValueError("an image part must hold PNG or JPEG bytes (unknown magic bytes)")
    return f"data:{mime};base64,{base64.b64encode(image).decode('ascii')}"


def encode_messages(messages: Sequence[Message]) -> list[dict[str, Any]]:
    """Messages in the wire format: image parts become `image_url` data URLs, text parts stay."""
    out = []
    for m in messages:
        content = m["content"]
        if not isinstance(content, str):
            parts = []
            for part in content:
                kind = part.get("type")
                if kind == "text":
                    parts.append({"type": "text", "text": str(part["text"])})
                elif kind == "image":
                    parts.append({"type": "image_url", "image_url": {"url": image_data_url(part["image"])}})
                elif kind == "image_url":
                    parts.append(part)
                else:
                    raise ValueError(f"unknown content part type {kind!r} (text, image or image_url)")
            content = parts
        out.append({"role": m["role"], "content": content})
    return out


def _server_message(body: bytes) -> str:
    """The error text a server sent ({"error": {"message": ...}} or raw), shortened for an error line."""
    text = body.decode("utf-8", "replace").strip()
    try:
        err = json.loads(text).get("error", text)
        text = err.get("message", str(err)) if isinstance(err, dict) else str(err)
    except (ValueError, AttributeError):
        pass
    return text[:300] or "(no message)"


class OpenAICompatLLM(LLM):
    """Chat completions over HTTP. See the module docstring; options:

    key_env: environment variable holding the API key (absent or empty: no Authorization header, as local
      servers want); max_concurrency: requests in flight at once; timeout_s: per request; retries: extra
      tries after the first on retryable failures; backoff_s / max_backoff_s: the first and largest wait;
      on_refusal: "raise" (LLMError) or "empty" (the refused prompt's completion is "");
      extra_body: more JSON fields for every request (e.g. {"top_p": 0.9}).
    """

    accepts_images = True

    def __init__(self, model: str, base_url: str, *, key_env: str = "OPENAI_API_KEY", max_concurrency: int = 8,
                 timeout_s: float = 120.0, retries: int = 4, backoff_s: float = 1.0, max_backoff_s: float = 30.0,
                 on_refusal: str = "raise", extra_body: dict[str, Any] | None = None):
        parsed = urllib.parse.urlparse(base_url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ValueError(f"the base URL must be http(s)://host[:port]/path, got {base_url!r}")
        if not model:
            raise ValueError("an OpenAI-compatible backend needs a model name")
        if on_refusal not in ("raise", "empty"):
            raise ValueError(f"on_refusal must be 'raise' or 'empty', got {on_refusal!r}")
        if max_concurrency < 1 or retries < 0 or timeout_s <= 0:
            raise ValueError("max_concurrency >= 1, retries >= 0 and timeout_s > 0 are needed")
        self.model, self.base_url = model, base_url.rstrip("/")
        self.url = f"{self.base_url}/chat/completions"
        self.name = f"openai:{model}@{self.base_url}"
        self.key_env = key_env
        self.max_concurrency, self.timeout_s, self.retries = int(max_concurrency), float(timeout_s), int(retries)
        self.backoff_s, self.max_backoff_s = float(backoff_s), float(max_backoff_s)
        self.on_refusal, self.extra_body = on_refusal, dict(extra_body or {})
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # the given URL only
        self._rng = random.Random()
        self._rng_lock = threading.Lock()

    # -- public -------------------------------------------------------------------------------------------

    def complete(self, prompts: Sequence[Prompt], *, max_tokens: int = 256, temperature: float = 0.0,
                 seed: int = 0) -> list[str]:
        bodies = [self._body(as_messages(p), max_tokens, temperature, seed) for p in prompts]
        if len(bodies) <= 1 or self.max_concurrency == 1:
            return [self._complete_one(b) for b in bodies]
        pool = concurrent.futures.ThreadPoolExecutor(min(self.max_concurrency, len(bodies)), "llm-http")
        try:
            futures = [pool.submit(self._complete_one, b) for b in bodies]
            return [f.result() for f in futures]
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # on a failure, the queued requests are not sent

    # -- one request -------------------------------------------------------------------------------------

    def _body(self, messages: list[Message], max_tokens: int, temperature: float, seed: int) -> bytes:
        body = {"model": self.model, "messages": encode_messages(messages), "max_tokens": int(max_tokens),
                "temperature": float(temperature), "seed": int(seed), **self.extra_body}
        return json.dumps(body).encode("utf-8")

    def _key(self) -> str:
        return os.environ.get(self.key_env, "") if self.key_env else ""

    def _complete_one(self, body: bytes) -> str:
        return self._parse(self._post(body))

    def _wait(self, attempt: int, retry_after: str | None) -> None:
        try:
            wait = float(retry_after) if retry_after is not None else None
        except ValueError:
            wait = None
        if wait is None:
            with self._rng_lock:
                wait = self._rng.uniform(0, min(self.max_backoff_s, self.backoff_s * 2**attempt))
        time.sleep(min(max(wait, 0.0), self.max_backoff_s))

    def _post(self, body: bytes) -> bytes:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        key = self._key()
        if key:
            headers["Authorization"] = f"Bearer {key}"
        tries = self.retries + 1
        for attempt in range(tries):
            last = attempt == tries - 1
            request = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
            try:
                with self._opener.open(request, timeout=self.timeout_s) as reply:
                    return reply.read()
            except urllib.error.HTTPError as e:
                detail = _server_message(e.read() if e.fp is not None else b"")
                if e.code in _RETRY_STATUS and not last:
                    self._wait(attempt, e.headers.get("Retry-After") if e.headers else None)
                    continue
                raise self._http_error(e.code, detail, attempt + 1) from None
            except (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError) as e:
                reason = getattr(e, "reason", e)
                if not last:
                    self._wait(attempt, None)
                    continue
                if isinstance(reason, TimeoutError):
                    raise LLMError(f"no reply from {self.url} within {self.timeout_s:g} s ({tries} tries)") from None
                raise LLMError(f"cannot reach the LLM server at {self.base_url} ({reason}; {tries} tries): is it "
                               f"running, and is the URL right?") from None
        raise AssertionError("unreachable")

    def _http_error(self, code: int, detail: str, tries: int) -> LLMError:
        if code in (401, 403):
            key = self._key()
            which = f"${self.key_env}" if self.key_env else "no key variable"
            shown = f"the key ...{key[-4:]} from {which}" if key else f"no key ({which} is not set)"
            return LLMError(f"the server at {self.base_url} rejected {shown} (HTTP {code}: {detail})")
        if code == 404:
            return LLMError(f"HTTP 404 from {self.url}: model {self.model!r} not found, or the base URL is wrong "
                            f"(OpenAI-compatible servers usually end in /v1): {detail}")
        if code in _RETRY_STATUS:
            return LLMError(f"HTTP {code} from {self.url} after {tries} tries: {detail}")
        return LLMError(f"HTTP {code} from {self.url}: the server rejected the request: {detail}")

    def _parse(self, raw: bytes) -> str:
        where = f"malformed reply from {self.url}"
        try:
            reply = json.loads(raw)
        except ValueError:
            raise LLMError(f"{where}: not JSON ({raw[:120]!r})") from None
        choices = reply.get("choices") if isinstance(reply, dict) else None
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            raise LLMError(f"{where}: no choices ({str(reply)[:160]})")
        choice = choices[0]
        message = choice.get("message")
        if choice.get("finish_reason") == "content_filter" or (isinstance(message, dict) and message.get("refusal")):
            why = message.get("refusal") if isinstance(message, dict) and message.get("refusal") else "content_filter"
            if self.on_refusal == "empty":
                return ""
            raise LLMError(f"model {self.model!r} at {self.base_url} refused the prompt ({str(why)[:200]})")
        if not isinstance(message, dict):
            raise LLMError(f"{where}: choices[0] has no message ({str(choice)[:160]})")
        content = message.get("content")
        if isinstance(content, list):  # some servers answer in parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise LLMError(f"{where}: choices[0].message has no text content ({str(message)[:160]})")
        return content
