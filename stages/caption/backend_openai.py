"""OpenAI-compatible chat-completions client (GPT-4o, vLLM, Ollama, LM Studio ...), standard library only.

The API key is read from an environment variable (``OPENAI_API_KEY`` or ``--api-key-env NAME``) at
request time and is never written to disk, the manifest or logs.  Retries: bounded, exponential
backoff (honouring ``Retry-After``) on 429, 5xx, timeouts and dropped connections; 401/403/404 and
malformed responses fail at once with a one-line reason.
"""

from __future__ import annotations

import base64
import http.client
import json
import logging
import os
import socket
import time
import urllib.error
import urllib.request
from dataclasses import dataclass

from stages.base import StageFailed, UsageError

DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o"
RETRY_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}


@dataclass(frozen=True)
class ChatClient:
    """One endpoint + model; reused across a batch (see :func:`get_client`)."""

    base_url: str = DEFAULT_BASE_URL
    model: str = DEFAULT_MODEL
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 60.0
    retries: int = 3
    backoff: float = 1.0
    max_backoff: float = 30.0
    max_tokens: int = 300

    @property
    def url(self) -> str:
        base = self.base_url.rstrip("/")
        return base if base.endswith("/chat/completions") else base + "/chat/completions"

    def _headers(self) -> dict[str, str]:
        h = {"Content-Type": "application/json", "Accept": "application/json", "User-Agent": "tehor-caption"}
        key = os.environ.get(self.api_key_env)
        if key:
            h["Authorization"] = f"Bearer {key}"
        return h

    def ask(self, prompt: str, image_png: bytes, log: logging.Logger | None = None) -> str:
        """Send ``prompt`` with the image (as a PNG data URL); return the answer text."""
        log = log or logging.getLogger("tehor")
        body = {
            "model": self.model,
            "temperature": 0,
            "max_tokens": self.max_tokens,
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "text", "text": prompt},
                        {"type": "image_url", "image_url": {"url": png_data_url(image_png)}},
                    ],
                }
            ],
        }
        data = json.dumps(body).encode()
        attempt = 0
        while True:
            attempt += 1
            req = urllib.request.Request(self.url, data=data, headers=self._headers(), method="POST")
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    payload = resp.read()
                return _answer_text(payload, self.url)
            except urllib.error.HTTPError as e:
                status = e.code
                detail = _error_detail(e)
                if status in (401, 403):
                    raise UsageError(
                        f"caption (openai): {self.url} answered {status} ({detail}) — set {self.api_key_env} "
                        f"to a valid key (or name another variable with --api-key-env)"
                    ) from None
                if status == 404:
                    raise UsageError(
                        f"caption (openai): {self.url} answered 404 ({detail}) — check --base-url and --model {self.model!r}"
                    ) from None
                if status not in RETRY_STATUS or attempt > self.retries:
                    raise StageFailed(
                        f"caption (openai): {self.url} answered {status} ({detail}) after {attempt} attempt(s)"
                    ) from None
                wait = _retry_after(e) or self.backoff * 2 ** (attempt - 1)
                reason = f"HTTP {status}"
            except (urllib.error.URLError, http.client.HTTPException, TimeoutError, socket.timeout, ConnectionError) as e:
                reason = getattr(e, "reason", e)
                if attempt > self.retries:
                    raise StageFailed(
                        f"caption (openai): no answer from {self.url} ({reason}) after {attempt} attempt(s); "
                        f"check --base-url or raise --timeout"
                    ) from None
                wait = self.backoff * 2 ** (attempt - 1)
            wait = min(wait, self.max_backoff)
            log.warning("caption (openai): %s, retry %d/%d in %.1fs", reason, attempt, self.retries, wait)
            time.sleep(wait)


def png_data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _answer_text(payload: bytes, url: str) -> str:
    try:
        obj = json.loads(payload)
        content = obj["choices"][0]["message"]["content"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, IndexError, TypeError):
        raise StageFailed(
            f"caption (openai): {url} did not return a chat completion (got {payload[:80]!r}); "
            f"is --base-url an OpenAI-compatible /v1 endpoint?"
        ) from None
    if isinstance(content, list):  # some servers answer with content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str) or not content.strip():
        raise StageFailed(f"caption (openai): {url} returned an empty answer")
    return content


def _error_detail(e: urllib.error.HTTPError) -> str:
    try:
        body = e.read()[:2000]
        obj = json.loads(body)
        msg = obj.get("error", {}).get("message") if isinstance(obj.get("error"), dict) else obj.get("error")
        return str(msg or e.reason)[:160]
    except Exception:
        return str(e.reason)[:160]


def _retry_after(e: urllib.error.HTTPError) -> float | None:
    value = e.headers.get("Retry-After") if e.headers else None
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None


_CLIENTS: dict[tuple, ChatClient] = {}


def get_client(**kwargs) -> ChatClient:
    """The one client per configuration in this process (a batch reuses it)."""
    key = tuple(sorted(kwargs.items()))
    if key not in _CLIENTS:
        _CLIENTS[key] = ChatClient(**kwargs)
    return _CLIENTS[key]
