"""The openai caption backend against a real chat-completions stand-in on 127.0.0.1.

The stand-in checks each request (image as a PNG data URL, the two prompts in order, the model,
the bearer key) and answers from a script: normal, slow, 429, 500, 401, 404, garbage.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from stages.base import StageFailed, UsageError
from stages.caption.backend_openai import get_client
from stages.caption.prompts import contact_prompt, holistic_prompt
from stages.caption.stage import STAGE, CaptionParams
from stages.core.imageio import write_rgb

KEY = "sk-test-not-a-real-key-123"


class FakeChatServer:
    """Chat-completions stand-in: ``script`` is a list of actions consumed one per request."""

    def __init__(self):
        self.script: list[tuple] = []
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                raw = self.rfile.read(length)
                server.requests.append({"path": self.path, "headers": dict(self.headers), "body": json.loads(raw)})
                action = server.script.pop(0) if server.script else ("status", 500, {})
                kind = action[0]
                if kind == "slow":
                    time.sleep(action[1])
                    action = ("ok", action[2])
                    kind = "ok"
                if kind == "ok":
                    body = json.dumps({"id": "x", "object": "chat.completion", "model": server.requests[-1]["body"]["model"],
                                       "choices": [{"index": 0, "finish_reason": "stop",
                                                    "message": {"role": "assistant", "content": action[1]}}]}).encode()
                    self._send(200, body, {})
                elif kind == "garbage":
                    self._send(200, action[1], {"Content-Type": "text/html"})
                else:
                    _, status, headers = action
                    body = json.dumps({"error": {"message": f"scripted {status}"}}).encode()
                    self._send(status, body, headers)

            def _send(self, status, body, headers):
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", headers.pop("Content-Type", "application/json"))
                    for k, v in headers.items():
                        self.send_header(k, v)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and went away

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.httpd.handle_error = lambda *a: None
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    s = FakeChatServer()
    yield s
    s.close()


@pytest.fixture
def ctx(stage_ctx, monkeypatch):
    img = np.zeros((20, 30, 3), np.float32)
    img[5:15, 10:20] = (0.9, 0.2, 0.1)
    write_rgb(stage_ctx.ws / "input.png", img)
    monkeypatch.setenv("TEHOR_TEST_KEY", KEY)
    return stage_ctx


def _params(server, **kw):
    base = dict(backend="openai", base_url=server.base_url, model="tiny-vlm", api_key_env="TEHOR_TEST_KEY",
                timeout=5.0, retries=2, retry_backoff=0.01, relation_matcher="rules")
    base.update(kw)
    return CaptionParams(**base)


def _caption(ctx):
    return json.loads((ctx.out / "caption.json").read_text())


def _texts_and_images(req):
    content = req["body"]["messages"][0]["content"]
    texts = [c["text"] for c in content if c["type"] == "text"]
    urls = [c["image_url"]["url"] for c in content if c["type"] == "image_url"]
    return texts, urls


def test_two_stage_prompting_and_request_format(server, ctx, caplog):
    server.script = [("ok", "Output: soccer ball, A man kicks the soccer ball with his right foot."),
                     ("ok", "Output: right foot")]
    caplog.set_level(logging.DEBUG)
    res = STAGE.run(ctx, _params(server))
    assert len(server.requests) == 2
    png = (ctx.ws / "input.png").read_bytes()
    for req in server.requests:
        assert req["path"] == "/v1/chat/completions"
        assert req["body"]["model"] == "tiny-vlm"
        assert req["headers"]["Authorization"] == f"Bearer {KEY}"
        texts, urls = _texts_and_images(req)
        assert len(urls) == 1 and urls[0].startswith("data:image/png;base64,")
        assert base64.b64decode(urls[0].split(",", 1)[1]) == png
    assert _texts_and_images(server.requests[0])[0] == [holistic_prompt()]
    assert _texts_and_images(server.requests[1])[0] == [
        contact_prompt("soccer ball", "A man kicks the soccer ball with his right foot.")]
    cap = _caption(ctx)
    assert cap["object"] == "soccer ball" and cap["contact"] == ["right foot"]
    assert cap["backend"] == "openai" and cap["model"] == "tiny-vlm" and res.backend == "openai"
    assert cap["raw"]["holistic_answer"].startswith("Output: soccer ball")
    assert cap["relations"][0]["relation"] == "kicking" and cap["relations"][0]["subject"] == ["right foot"]
    # the key is never written anywhere
    assert KEY not in (ctx.out / "caption.json").read_text()
    assert KEY not in caplog.text


def test_429_then_success_honours_retry_after(server, ctx):
    server.script = [("status", 429, {"Retry-After": "0"}), ("ok", "Output: cup, A woman holds a cup."),
                     ("status", 503, {}), ("ok", "left hand, right hand")]
    STAGE.run(ctx, _params(server))
    assert len(server.requests) == 4
    assert _caption(ctx)["contact"] == ["left hand", "right hand"]


def test_500_until_retries_exhausted(server, ctx):
    server.script = [("status", 500, {})] * 5
    with pytest.raises(StageFailed, match=r"500 .* after 3 attempt"):
        STAGE.run(ctx, _params(server, retries=2))
    assert len(server.requests) == 3


def test_slow_answer_times_out_then_retries(server, ctx):
    server.script = [("slow", 1.0, "Output: chair, A man sits on a chair."),
                     ("ok", "Output: chair, A man sits on a chair."), ("ok", "Output: hips")]
    STAGE.run(ctx, _params(server, timeout=0.3, retries=1))
    assert _caption(ctx)["contact"] == ["hips"]


def test_always_slow_fails_with_timeout_message(server, ctx):
    server.script = [("slow", 0.8, "x")] * 3
    with pytest.raises(StageFailed, match="no answer from .* after 2 attempt"):
        STAGE.run(ctx, _params(server, timeout=0.2, retries=1))


def test_garbage_body(server, ctx):
    server.script = [("garbage", b"<html>gateway</html>")]
    with pytest.raises(StageFailed, match="did not return a chat completion"):
        STAGE.run(ctx, _params(server))


@pytest.mark.parametrize("status, needle", [(401, "TEHOR_TEST_KEY"), (404, "--model 'tiny-vlm'")])
def test_auth_and_not_found_are_usage_errors(server, ctx, status, needle):
    server.script = [("status", status, {})]
    with pytest.raises(UsageError, match=needle) as e:
        STAGE.run(ctx, _params(server))
    assert len(server.requests) == 1  # no retry
    assert KEY not in str(e.value)


def test_malformed_holistic_answer(server, ctx):
    server.script = [("ok", "I'm sorry, I can't help with that")]
    with pytest.raises(StageFailed, match="malformed holistic answer"):
        STAGE.run(ctx, _params(server))


def test_unmapped_contact_is_kept_and_reported(server, ctx):
    server.script = [("ok", "**Output:** bicycle, A man rides a bicycle."),
                     ("ok", "Output: hips, handlebar grip, the viewer's left foot")]
    res = STAGE.run(ctx, _params(server))
    cap = _caption(ctx)
    assert cap["contact"] == ["hips", "left hand", "right hand"]  # "handlebar grip" -> the hands
    assert "the viewer's left foot" in cap["raw"]["unmapped"]
    assert res.info["unmapped"] == cap["raw"]["unmapped"]


def test_no_key_sends_no_authorization(server, ctx, monkeypatch):
    monkeypatch.delenv("TEHOR_TEST_KEY")
    server.script = [("ok", "Output: box, A man sits on a box."), ("ok", "none")]
    STAGE.run(ctx, _params(server))
    assert "Authorization" not in server.requests[0]["headers"]
    assert _caption(ctx)["contact"] == []


def test_batch_reuses_one_client(server):
    a = get_client(base_url=server.base_url, model="m", api_key_env="K", timeout=1.0, retries=0, backoff=0.0)
    b = get_client(base_url=server.base_url, model="m", api_key_env="K", timeout=1.0, retries=0, backoff=0.0)
    assert a is b


def test_connection_refused(ctx):
    with pytest.raises(StageFailed, match="no answer from http://127.0.0.1:9/"):
        STAGE.run(ctx, CaptionParams(backend="openai", base_url="http://127.0.0.1:9/v1", model="m",
                                     timeout=0.5, retries=1, retry_backoff=0.01))


def test_large_image_is_downscaled_before_sending(server, stage_ctx):
    from io import BytesIO

    from PIL import Image

    write_rgb(stage_ctx.ws / "input.png", np.full((300, 500, 3), 0.3, np.float32))
    server.script = [("ok", "Output: box, A man sits on a box."), ("ok", "hips")]
    STAGE.run(stage_ctx, _params(server, max_image_side=100))
    url = _texts_and_images(server.requests[0])[1][0]
    with Image.open(BytesIO(base64.b64decode(url.split(",", 1)[1]))) as im:
        assert im.format == "PNG" and im.size == (100, 60)


def test_empty_answer(server, ctx):
    server.script = [("ok", "   ")]
    with pytest.raises(StageFailed, match="empty answer"):
        STAGE.run(ctx, _params(server))
