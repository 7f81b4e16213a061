"""Hostile and broken VLM servers, replies and API keys (issue 13: no tracebacks, hangs or key leaks).

``HostileServer`` (127.0.0.1 only) picks a behaviour from the first path segment of each request:
``{base}/<behaviour>/v1/chat/completions`` (openai) or ``{base}/<behaviour>/api/chat`` (ollama). Every
behaviour is driven through both backends and ``ask_with_fallback``, some through ``dextele vlm ask
--fallback`` and ``dextele grasp sim``; generated cases (hypothesis, derandomized so counts repeat) cover
reply texts, raw bodies and keys. What every case asserts: no exception but ``VLMError`` (no traceback),
the fallback is used, the call ends within ``timeout_s`` + slack, and the key is in no output or log.
"""

import functools
import gzip
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from dextele.cli import main
from dextele.errors import VLMError
from dextele.vlm import GraspContext, ask_with_fallback, make_backend
from dextele.vlm.errors import APIKeyError
from dextele.vlm.http import MAX_BODY_BYTES, api_key_from_env, looks_like_env_name, redact
from dextele.io import json_depth
from dextele.vlm.parse import MAX_JSON_DEPTH, MAX_REPLY_CHARS, parse_reply

GOOD = '{"category": "beer can", "force_g": 270, "confidence": 0.8}'
IMAGE = np.zeros((8, 8, 3), np.uint8)
CTX = GraspContext(object_hint="beer can", force_range_g=(10.0, 800.0), fallback_force_g=40.0)
TIMEOUT_S = 0.5
SLACK_S = 1.0
KEY_ENV = "DEXTELE_HARDENING_KEY"


def envelope(protocol: str, content) -> bytes:
    """The protocol's reply around ``content`` (the model's text)."""
    if protocol == "openai":
        return json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}).encode()
    return json.dumps({"model": "m", "message": {"role": "assistant", "content": content}, "done": True}).encode()


def _send(h, status: int, body: bytes, ctype: str = "application/json", headers=(), length=None):
    h.send_response(status)
    h.send_header("Content-Type", ctype)
    h.send_header("Content-Length", str(len(body) if length is None else length))
    for name, value in headers:
        h.send_header(name, value)
    h.end_headers()
    h.wfile.write(body)


def _drip(h, data: bytes, every_s: float = 0.25, limit_s: float = 6.0):
    start = time.monotonic()
    for i in range(len(data)):
        if time.monotonic() - start > limit_s:
            return
        h.wfile.write(data[i:i + 1])
        h.wfile.flush()
        time.sleep(every_s)


def _endless_chunked(h):
    h.send_response(200)
    h.send_header("Content-Type", "application/json")
    h.send_header("Transfer-Encoding", "chunked")
    h.end_headers()
    chunk = b"[" * 65536
    for _ in range(2 * MAX_BODY_BYTES // len(chunk) + 16):
        h.wfile.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))


@functools.cache
def _gzip_bomb() -> bytes:
    return gzip.compress(b" " * (64 * 1024 * 1024), compresslevel=9)  # 64 KiB that inflate to 64 MiB

# behaviour -> (handler(h, protocol), the reply is usable)
BEHAVIOURS = {
    "ok": (lambda h, p: _send(h, 200, envelope(p, GOOD)), True),
    "json-as-text": (lambda h, p: _send(h, 200, envelope(p, GOOD), ctype="text/html; charset=latin-1"), True),
    "deep-body": (lambda h, p: _send(h, 200, b'{"choices": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"), False),
    "deep-unclosed-body": (lambda h, p: _send(h, 200, b'{"message": ' + b'{"a": ' * 100_000), False),
    "deep-content": (lambda h, p: _send(h, 200, envelope(p, '{"category": ' + "[" * 60_000)), False),
    "deep-content-quoted": (lambda h, p: _send(h, 200, envelope(p, 'It is 5" tall {"a": ' + "[" * 30_000)), False),
    "deep-content-stray-close": (lambda h, p: _send(h, 200, envelope(p, "]" * 10_000 + '{"a":' * 10_000)), False),
    "long-content": (lambda h, p: _send(h, 200, envelope(p, "x" * (MAX_REPLY_CHARS + 1) + GOOD)), False),
    "huge-body": (lambda h, p: _send(h, 200, b" " * (MAX_BODY_BYTES + 1024 * 1024)), False),
    "endless-chunked": (lambda h, p: _endless_chunked(h), False),
    "gzip-bomb": (lambda h, p: _send(h, 200, _gzip_bomb(), headers=[("Content-Encoding", "gzip")]), False),
    "drip-body": (lambda h, p: (_send(h, 200, b"", length=len(envelope(p, GOOD))), _drip(h, envelope(p, GOOD))),
                  False),
    "drip-headers": (lambda h, p: _drip(h, b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n"), False),
    "silent": (lambda h, p: time.sleep(4 * TIMEOUT_S), False),
    "html": (lambda h, p: _send(h, 200, b"<html><body>proxy login</body></html>", ctype="text/html"), False),
    "bad-utf8": (lambda h, p: _send(h, 200, b'{"choices": "\xff\xfe\xfa"}'), False),
    "truncated": (lambda h, p: _send(h, 200, envelope(p, GOOD)[:20], length=5000), False),
    "status-500": (lambda h, p: _send(h, 500, b'{"error": {"message": "boom"}}'), False),
    "redirect": (lambda h, p: _send(h, 302, b"", headers=[("Location", "http://127.0.0.1:9/elsewhere")]), False),
    "reset": (lambda h, p: h.connection.shutdown(socket.SHUT_RDWR), False),
    "empty": (lambda h, p: _send(h, 200, b""), False),
    "null": (lambda h, p: _send(h, 200, b"null"), False),
    "list-body": (lambda h, p: _send(h, 200, b"[1, 2, 3]"), False),
    "content-parts-bad": (lambda h, p: _send(h, 200, envelope(p, [{"text": 5}, {"text": None}, "x"])), False),
    "content-number": (lambda h, p: _send(h, 200, envelope(p, 12345)), False),
    "nan-force": (lambda h, p: _send(h, 200, envelope(p, '{"category": "x", "force_g": NaN, "confidence": 1}')),
                  False),
    "huge-int": (lambda h, p: _send(h, 200, envelope(p, '{"category": "x", "force_g": ' + "9" * 5000 + "}")), False),
}
FAILING = sorted(name for name, (_, usable) in BEHAVIOURS.items() if not usable)


class HostileServer:
    """A threaded HTTP server on 127.0.0.1 whose behaviour is chosen by the request path."""

    def __init__(self):
        self.raw: dict[str, bytes] = {}
        self.auth_seen: list[str] = []
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                auth = self.headers.get("Authorization", "no key")
                owner.auth_seen.append(auth)
                behaviour, _, rest = self.path.lstrip("/").partition("/")
                protocol = "openai" if rest.startswith("v1/") else "ollama"
                try:
                    if behaviour in owner.raw:
                        _send(self, 200, owner.raw[behaviour])
                    elif behaviour == "echo-401":
                        _send(self, 401, json.dumps({"error": {"message": f"bad key {auth!r} / {auth}"}}).encode())
                    elif behaviour == "echo-content":
                        _send(self, 200, envelope(protocol, f"you sent {auth} {auth!r} {GOOD}"))
                    elif behaviour == "echo-redirect":
                        _send(self, 307, auth.encode("latin-1"), headers=[("Location", f"http://x/{auth.split()[-1]}")])
                    else:
                        BEHAVIOURS[behaviour][0](self, protocol)
                except (BrokenPipeError, ConnectionResetError, OSError):
                    pass  # the client gave up, as it should

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()
        self.root = "http://127.0.0.1:%d" % self.httpd.server_address[1]

    def base_url(self, protocol: str, behaviour: str) -> str:
        return f"{self.root}/{behaviour}" + ("/v1" if protocol == "openai" else "")

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def hostile():
    srv = HostileServer()
    yield srv
    srv.close()


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for var in list(os.environ):
        if var.startswith("DEXTELE_VLM_"):
            monkeypatch.delenv(var)
    monkeypatch.delenv(KEY_ENV, raising=False)


def backend(srv, protocol, behaviour, **options):
    opts = dict(base_url=srv.base_url(protocol, behaviour), model="m", timeout_s=TIMEOUT_S, retries=1,
                backoff_s=0.01)
    if protocol == "openai":
        opts["api_key_env"] = KEY_ENV
    opts.update(options)
    return make_backend(protocol, **opts)


def timed_fallback(vlm):
    start = time.monotonic()
    est = ask_with_fallback(vlm, IMAGE, CTX)
    return est, time.monotonic() - start


# ---------------------------------------------------------------------------------------------------------
# Hostile servers through both backends


@pytest.mark.parametrize("protocol", ["openai", "ollama"])
@pytest.mark.parametrize("behaviour", FAILING)
def test_hostile_server_falls_back_in_time(hostile, protocol, behaviour):
    est, elapsed = timed_fallback(backend(hostile, protocol, behaviour))
    assert est.fallback and est.force_g == 40.0 and est.note.startswith("fallback to 40 g")
    assert "\n" not in est.note and len(est.note) < 800
    assert elapsed < TIMEOUT_S + SLACK_S, f"{behaviour}: {elapsed:.2f} s"


@pytest.mark.parametrize("protocol", ["openai", "ollama"])
@pytest.mark.parametrize("behaviour", ["ok", "json-as-text"])
def test_usable_replies_still_work(hostile, protocol, behaviour):
    est = backend(hostile, protocol, behaviour).ask(IMAGE, CTX)
    assert (est.category, est.force_g, est.fallback) == ("beer can", 270.0, False)


@pytest.mark.parametrize("behaviour, message", [
    ("deep-body", f"more than the {MAX_JSON_DEPTH} accepted"),
    ("deep-content", f"more than the {MAX_JSON_DEPTH} accepted"),
    ("deep-content-quoted", "nested too deep"),
    ("deep-content-stray-close", f"more than the {MAX_JSON_DEPTH} accepted"),
    ("long-content", f"more than the {MAX_REPLY_CHARS} accepted"),
    ("huge-body", f"longer than {MAX_BODY_BYTES} bytes (not retried)"),
    ("endless-chunked", f"longer than {MAX_BODY_BYTES} bytes"),
    ("gzip-bomb", f"longer than {MAX_BODY_BYTES} bytes"),
    ("drip-body", "timed out after 0.5 s"),
    ("drip-headers", "timed out after 0.5 s"),
    ("bad-utf8", "body is not UTF-8"),
    ("truncated", "connection failed (RemoteProtocolError"),
    ("redirect", "HTTP 302 Found; redirects are not followed (the key would travel along): set base_url to "
                 "'http://127.0.0.1:9/elsewhere' (not retried)"),
    ("html", "body is not JSON"),
])
def test_each_failure_says_what_happened(hostile, behaviour, message):
    # the deadline is what the drip cases test; the others get one they cannot reach on a loaded machine (a
    # gzip bomb's 4 MiB took longer than 0.5 s to read once in CI, and the timeout was reported instead)
    timeout = TIMEOUT_S if behaviour.startswith("drip") else 10 * TIMEOUT_S
    with pytest.raises(VLMError) as info:
        backend(hostile, "openai", behaviour, timeout_s=timeout).ask(IMAGE, CTX)
    assert message in str(info.value)


def test_drip_feed_is_bounded_by_the_whole_deadline_not_per_read(hostile):
    """A byte every 0.25 s never trips a per-read timeout; the deadline covers all attempts and waits."""
    start = time.monotonic()
    with pytest.raises(VLMError, match=r"timed out after 1.5 s \(after 1 attempt\)"):
        backend(hostile, "ollama", "drip-body", timeout_s=1.5, retries=3).ask(IMAGE, CTX)
    assert time.monotonic() - start < 1.5 + 0.5


def test_retries_stop_at_the_deadline(hostile):
    """Ten retries with back-off do not outlast timeout_s: the call gives up either before a retry it has no
    time for, or when the attempt in flight reaches the deadline (which one depends on the machine's load)."""
    start = time.monotonic()
    with pytest.raises(VLMError, match=r"no time left for a retry within timeout_s 0\.5 s|timed out after 0\.5 s"):
        backend(hostile, "ollama", "status-500", retries=10, backoff_s=0.15).ask(IMAGE, CTX)
    assert time.monotonic() - start < TIMEOUT_S + 0.5


# ---------------------------------------------------------------------------------------------------------
# Generated reply texts and bodies

_json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["category", "force_g", "confidence", "x"]) | st.text(max_size=5), inner, max_size=4),
    max_leaves=20)
_reply_texts = st.one_of(
    st.text(max_size=300),
    _json_values.map(json.dumps),
    st.builds(lambda pre, v, post: f"{pre}{json.dumps(v)}{post}", st.text(max_size=30), _json_values,
              st.text(max_size=30)),
    st.builds(lambda n, opener, tail: opener * n + tail, st.integers(0, 5000),
              st.sampled_from(["[", "{", '{"a":', '"[', "]", '{"category":[']), st.sampled_from(["", GOOD, "]}"])),
)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(_reply_texts)
def test_generated_replies_parse_or_raise_vlm_error(text):
    try:
        est = parse_reply(text, CTX)
    except VLMError as exc:
        assert "\n" not in str(exc)
    else:
        assert 10.0 <= est.force_g <= 800.0 and 0.0 <= est.confidence <= 1.0


_bodies = st.one_of(
    st.binary(max_size=200),
    _json_values.map(lambda v: json.dumps(v).encode()),
    _json_values.map(lambda v: json.dumps({"choices": [{"message": {"content": v}}], "message": {"content": v}})
                     .encode()),
    _reply_texts.map(lambda t: envelope("openai", t)),
    _reply_texts.map(lambda t: envelope("ollama", t)),
)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=_bodies, protocol=st.sampled_from(["openai", "ollama"]))
def test_generated_bodies_over_http_never_escape_the_fallback(hostile, body, protocol):
    name = f"raw{len(hostile.raw)}"
    hostile.raw[name] = body
    est, elapsed = timed_fallback(backend(hostile, protocol, name, retries=0))
    assert elapsed < TIMEOUT_S + SLACK_S
    assert est.fallback or 10.0 <= est.force_g <= 800.0


def test_json_depth_counts_only_structure():
    assert json_depth("") == 0 and json_depth("plain") == 0
    assert json_depth('{"a": [1, {"b": []}]}') == 4
    assert json_depth('{"a": "[[[[{{{{"}') == 1
    assert json_depth('{"a": "\\"[[["}') == 1                   # an escaped quote does not end the string
    assert json_depth("]]]] [[") == 2                            # stray closers do not hide depth
    assert json_depth('"never closed [[[[') == 0


# ---------------------------------------------------------------------------------------------------------
# The CLI: exit codes and one line, no traceback


@pytest.fixture(scope="module")
def image_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("vlm") / "view.png"
    Image.fromarray(IMAGE).save(path)
    return str(path)


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as info:
        main(args)
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


@pytest.mark.parametrize("behaviour", ["deep-body", "deep-content", "drip-body", "gzip-bomb", "truncated",
                                       "bad-utf8", "redirect"])
def test_cli_ask_with_fallback_exits_0_in_time(hostile, image_path, capsys, behaviour):
    start = time.monotonic()
    code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "openai", "--base-url",
                              hostile.base_url("openai", behaviour), "--timeout", str(TIMEOUT_S), "--retries", "1",
                              "--fallback", "--json"], capsys)
    assert time.monotonic() - start < TIMEOUT_S + SLACK_S
    assert code == 0 and json.loads(out)["fallback"] is True


def test_cli_ask_without_fallback_is_one_line_exit_1(hostile, image_path, capsys):
    code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "ollama", "--base-url",
                              hostile.base_url("ollama", "deep-body"), "--timeout", "1"], capsys)
    assert code == 1 and out == "" and err.startswith("Error: ollama: ") and err.count("\n") == 1


def test_cli_catalog_without_object_is_bad_input(image_path, capsys):
    code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "catalog"], capsys)
    assert code == 2
    assert err == "Error: --object: backend 'catalog' does no vision and needs the object's label, " \
                  "e.g. --object 'paper cup'\n"


@pytest.mark.parametrize("behaviour", ["deep-content", "drip-body"])
def test_grasp_sim_falls_back(hostile, capsys, monkeypatch, behaviour):
    monkeypatch.setenv("DEXTELE_VLM_BASE_URL", hostile.base_url("ollama", behaviour))
    monkeypatch.setenv("DEXTELE_VLM_TIMEOUT_S", str(TIMEOUT_S))
    monkeypatch.setenv("DEXTELE_VLM_RETRIES", "0")
    code, out, err = run_cli(["grasp", "sim", "--object", "beer-can", "--policy", "position", "--vlm", "ollama",
                              "--json"], capsys)
    summary = json.loads(out)
    assert code == 0 and summary["vlm_fallback"] is True


def test_subprocess_has_no_traceback_and_ends_in_time(hostile, image_path):
    """The real command line, as a user runs it: stderr is the warning line, never a traceback."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DEXTELE_VLM_")}
    start = time.monotonic()
    proc = subprocess.run([str(Path(sys.executable).with_name("dextele")), "vlm", "ask", image_path, "--backend", "ollama",
                           "--base-url", hostile.base_url("ollama", "deep-unclosed-body"), "--timeout", "1",
                           "--fallback"], capture_output=True, text=True, timeout=30, env=env)
    assert proc.returncode == 0 and "FALLBACK" in proc.stdout
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") <= 1
    assert time.monotonic() - start < 20


# ---------------------------------------------------------------------------------------------------------
# API keys never leak

LEAKY_KEYS = ["sk-live-7Hq2Zp9Xw\r", "sk-live-7Hq2Zp9Xw\n", "sk-live-7Hq2Zp9Xw\r\n", "  sk-live-7Hq2Zp9Xw  ",
              "\tsk-live-7Hq2Zp9Xw"]
BAD_KEYS = ["sk-live-7Hq2Zp9Xwé", "sk-live-7Hq2\rZp9Xw", "sk-live 7Hq2Zp9Xw", "sk-live-7Hq2Zp9Xw\x1b[0m",
            "ключ-7Hq2Zp9Xw"]
PASTED_KEYS = ["sk-proj-7Hq2Zp9XwLm4", "7Hq2Zp9XwLm4Tt8Rr6Ee", "a3f9c2e18b7d4f60a1b2c3d4e5f60718", "AIzaSyA1b2C3d4E5",
               "0b5e8c4a-1d2f-4e6a-9b3c-7d8e9f0a1b2c", "sk-ant-api03-" + "x" * 40]


def _assert_no_key(key: str, *texts: str):
    core = key.strip()
    for text in texts:
        assert core not in text and repr(core)[1:-1] not in text


@pytest.mark.parametrize("key", LEAKY_KEYS)
@pytest.mark.parametrize("behaviour", ["echo-401", "echo-content", "echo-redirect", "ok"])
def test_keys_with_surrounding_whitespace_are_stripped_and_never_shown(hostile, image_path, capsys, caplog,
                                                                       monkeypatch, key, behaviour):
    monkeypatch.setenv(KEY_ENV, key)
    with caplog.at_level(logging.DEBUG):
        code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "openai", "--base-url",
                                  hostile.base_url("openai", behaviour), "--api-key-env", KEY_ENV, "--timeout", "1",
                                  "--retries", "0", "--fallback", "--json"], capsys)
    assert code == 0
    assert hostile.auth_seen[-1] == f"Bearer {key.strip()}"
    assert json.loads(out)["fallback"] is (behaviour in ("echo-401", "echo-redirect"))
    _assert_no_key(key, out, err, caplog.text)


@pytest.mark.parametrize("key", BAD_KEYS)
@pytest.mark.parametrize("fallback", [False, True])
def test_unsendable_keys_are_refused_without_showing_them(hostile, image_path, capsys, caplog, monkeypatch, key,
                                                          fallback):
    monkeypatch.setenv(KEY_ENV, key)
    sent = len(hostile.auth_seen)
    with caplog.at_level(logging.DEBUG):
        code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "openai", "--base-url",
                                  hostile.base_url("openai", "ok"), "--api-key-env", KEY_ENV, "--timeout", "1"]
                                 + (["--fallback", "--json"] if fallback else []), capsys)
    assert len(hostile.auth_seen) == sent  # nothing was sent
    if fallback:
        assert code == 0 and "the API key holds" in json.loads(out)["note"]
    else:
        assert code == 2 and err.startswith(f"Error: ${KEY_ENV}: the API key holds ") and err.count("\n") == 1
    for part in key.strip().replace("\r", " ").split():
        _assert_no_key(part, out, err, caplog.text)


@pytest.mark.parametrize("key", PASTED_KEYS)
def test_a_key_pasted_as_the_variable_name_is_refused_unechoed(image_path, capsys, monkeypatch, key):
    code, out, err = run_cli(["vlm", "ask", image_path, "--backend", "openai", "--api-key-env", key], capsys)
    assert code == 2 and "looks like a key; pass the NAME of an environment variable" in err
    _assert_no_key(key, out, err)
    monkeypatch.setenv("DEXTELE_VLM_API_KEY_ENV", key)
    for args in (["vlm", "backends"], ["vlm", "backends", "--json"]):
        code, out, err = run_cli(args, capsys)
        assert code == 2 and "DEXTELE_VLM_API_KEY_ENV" in err and "looks like a key" in err
        _assert_no_key(key, out, err)


@pytest.mark.parametrize("name", ["OPENAI_API_KEY", "ARK_API_KEY", "DEXTELE_TEST_VLM_KEY", "my_key", "_K", "Key2"])
def test_real_variable_names_are_accepted(name):
    assert looks_like_env_name(name)
    assert make_backend("openai", api_key_env=name).options.api_key_env == name


@settings(max_examples=150, deadline=None, derandomize=True)
@given(core=st.text(st.characters(min_codepoint=33, max_codepoint=126), min_size=12, max_size=40),
       around=st.sampled_from(["", "\r", "\n", "\r\n", " ", "\t"]))
def test_generated_keys_are_stripped_or_refused_and_redacted(core, around):
    os.environ[KEY_ENV] = around + core + around
    try:
        assert api_key_from_env(KEY_ENV) == core
    finally:
        del os.environ[KEY_ENV]
    message = f"error: Bearer {core!r} / {json.dumps(core)} / {core}"
    assert core not in redact(message, core)
    for bad in ("\r", "é", "\x07", " "):
        os.environ[KEY_ENV] = core[:6] + bad + core[6:]
        try:
            with pytest.raises(APIKeyError) as info:
                api_key_from_env(KEY_ENV)
        finally:
            del os.environ[KEY_ENV]
        assert core not in str(info.value)
