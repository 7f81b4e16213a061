"""JSON over HTTP for the network backends: one POST under one deadline, retries and exponential backoff.

Retried: HTTP 429 and 5xx, timeouts and connection failures; the wait is the server's ``Retry-After``
when it sends one, else ``backoff_s * 2**attempt``. Not retried: every other 4xx and 3xx (a wrong key or
model does not get better by asking again; redirects are not followed). ``timeout_s`` is a deadline for
the whole call, however slowly the server sends. A reply body is read up to :data:`MAX_BODY_BYTES` and
decoded only when its nesting is within :data:`~dextele.vlm.parse.MAX_JSON_DEPTH`. Every failure is a
:class:`~dextele.errors.VLMError` naming the URL and the status; the API key is never part of a message,
a log line or a returned text (:func:`redact`).
"""

from __future__ import annotations

import collections
import contextlib
import email.utils
import json
import logging
import os
import re
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterator, Optional

import httpx
from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt, field_validator

from dextele.errors import VLMError
from dextele.vlm.base import BackendOptions
from dextele.vlm.errors import APIKeyError
from dextele.vlm.parse import loads_bounded

log = logging.getLogger("dextele.vlm")

MAX_BODY_BYTES = 4 * 1024 * 1024
"""Longest reply body read [bytes], after content decoding (a gzip bomb stops here too)."""


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry.

    Attributes:
        retries: Extra attempts after the first (0 = try once).
        backoff_s: First backoff wait [s]; doubles each attempt.
        max_wait_s: Longest single wait [s]; a ``Retry-After`` beyond it ends the retries.
    """

    retries: int = 2
    backoff_s: float = 0.5
    max_wait_s: float = 30.0


class HTTPOptions(BackendOptions):
    """Options every network backend has.

    Attributes:
        base_url: Root of the API (``http://`` or ``https://``), without the endpoint path.
        model: The model name the server knows.
        timeout_s: Deadline of the whole request, every attempt and wait included [s].
        retries: Extra attempts after the first on 429, 5xx, timeouts and connection failures.
        backoff_s: First wait between attempts [s], doubling each time (a ``Retry-After`` wins).
        max_wait_s: Longest wait between attempts [s].
        temperature: Sampling temperature (0 = most deterministic).
        max_image_side: Images are downscaled so that no side exceeds this [px].
    """

    base_url: str
    model: str
    timeout_s: PositiveFloat = 30.0
    retries: NonNegativeInt = 2
    backoff_s: float = Field(0.5, ge=0)
    max_wait_s: float = Field(30.0, ge=0)
    temperature: float = Field(0.0, ge=0)
    max_image_side: PositiveInt = 1024

    @field_validator("base_url")
    @classmethod
    def _http_url(cls, value: str) -> str:
        if not value.startswith(("http://", "https://")):
            raise ValueError("expected an http:// or https:// URL")
        return value.rstrip("/")

    def policy(self) -> RetryPolicy:
        """The retry policy these options describe."""
        return RetryPolicy(retries=self.retries, backoff_s=self.backoff_s, max_wait_s=self.max_wait_s)


def redact(text: str, secret: Optional[str]) -> str:
    """``text`` with every occurrence of ``secret`` replaced by ``***``.

    Also replaced: ``secret`` without surrounding whitespace and ``secret`` as ``repr`` and JSON escape it
    (``\\r``, ``\\u00e9``), the forms in which error texts quote a header value.
    """
    if not secret:
        return text
    forms = {secret, secret.strip(), repr(secret)[1:-1], json.dumps(secret)[1:-1]} - {""}
    for form in sorted(forms, key=len, reverse=True):
        text = text.replace(form, "***")
    return text


ENV_VAR_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
"""What an environment variable name looks like (POSIX portable names, any case)."""


def looks_like_env_name(value: str) -> bool:
    """Whether ``value`` can be the NAME of the variable holding an API key, not the key itself.

    A name matches :data:`ENV_VAR_NAME` and is at most 64 characters. Keys pasted in its place are refused
    even when they match: at least 16 characters mixing lower case, upper case and digits, or at least 20
    characters of letters and digits with no ``_`` (hex and base62 tokens).

    Args:
        value: The ``api_key_env`` option.
    """
    if not ENV_VAR_NAME.fullmatch(value) or len(value) > 64:
        return False
    has_digit = any(c.isdigit() for c in value)
    mixed_case = any(c.islower() for c in value) and any(c.isupper() for c in value)
    random_looking = (len(value) >= 16 and has_digit and mixed_case) or (len(value) >= 20 and has_digit
                                                                         and "_" not in value)
    return not random_looking


def api_key_from_env(var: str) -> Optional[str]:
    """The API key in environment variable ``var``, without surrounding whitespace (a CRLF file's ``\\r``).

    Args:
        var: The variable's name.

    Returns:
        The key, or None when the variable is unset or blank.

    Raises:
        APIKeyError: the key holds a character an HTTP header cannot carry (non-ASCII, a control character,
            inner whitespace); the message says which kind and where, never the key.
    """
    key = os.environ.get(var, "").strip()
    if not key:
        return None
    for index, char in enumerate(key):
        if not char.isascii():
            kind = "a non-ASCII character"
        elif not char.isprintable() or char.isspace():
            kind = "a control or whitespace character"
        else:
            continue
        raise APIKeyError(f"${var}: the API key holds {kind} at position {index + 1}; expected "
                          "printable ASCII (the key is not shown; check how it was copied into the variable)")
    return key


def retry_after_s(value: Optional[str], now: Optional[float] = None) -> Optional[float]:
    """Seconds to wait from a ``Retry-After`` header (delta seconds or an HTTP date), None when absent or bad."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


def _body_excerpt(body: str, secret: Optional[str], n: int = 200) -> str:
    text = body
    try:
        data = loads_bounded(body, "error body", max_chars=None)
        if isinstance(data, dict) and "error" in data:
            err = data["error"]
            text = err.get("message", json.dumps(err)) if isinstance(err, dict) else str(err)
    except (ValueError, VLMError):
        pass
    text = " ".join(redact(str(text), secret).split())
    return text if len(text) <= n else text[: n - 3] + "..."


class _SecretFilter(logging.Filter):
    """Scrubs the API keys of requests in flight from httpx's and httpcore's own log records (their DEBUG
    lines list response headers, where a careless server may echo the key)."""

    def __init__(self):
        super().__init__()
        self._lock = threading.Lock()
        self._secrets: collections.Counter[str] = collections.Counter()

    @contextlib.contextmanager
    def active(self, secret: Optional[str]) -> Iterator[None]:
        """Scrub ``secret`` from the records logged while the block runs."""
        if not secret:
            yield
            return
        with self._lock:
            self._secrets[secret] += 1
        try:
            yield
        finally:
            with self._lock:
                self._secrets[secret] -= 1
                if self._secrets[secret] <= 0:
                    del self._secrets[secret]

    def filter(self, record: logging.LogRecord) -> bool:
        with self._lock:
            secrets = list(self._secrets)
        if secrets:
            message = record.getMessage()
            scrubbed = message
            for secret in secrets:
                scrubbed = redact(scrubbed, secret)
            if scrubbed != message:
                record.msg, record.args = scrubbed, None
        return True


_SECRETS = _SecretFilter()
for _name in ("httpx", "httpcore.connection", "httpcore.http11", "httpcore.http2", "httpcore.proxy", "httpcore.socks"):
    logging.getLogger(_name).addFilter(_SECRETS)  # every logger httpx and httpcore log to (httpcore imports late)


@dataclass(frozen=True)
class _Reply:
    status: int
    reason: str
    retry_after: Optional[str]
    location: Optional[str]
    body: bytes


class _BodyTooLarge(Exception):
    pass


class _Exchange(threading.Thread):
    """One POST, read to the end (at most :data:`MAX_BODY_BYTES`), in a daemon thread.

    httpx's timeouts bound each socket operation, not the whole exchange: a server dripping one byte per
    second never trips a 30 s read timeout. The caller waits for this thread until its deadline and then
    stops waiting (:meth:`cancel`); the thread itself ends at its next chunk or its own timeout.
    """

    def __init__(self, url: str, payload: dict[str, Any], headers: Optional[dict[str, str]], timeout_s: float,
                 secret: Optional[str]):
        super().__init__(name="dextele-vlm-http", daemon=True)
        self.url, self.payload, self.headers, self.timeout_s = url, payload, headers, timeout_s
        self.secret = secret
        self.reply: Optional[_Reply] = None
        self.error: Optional[BaseException] = None
        self._cancelled = threading.Event()

    def cancel(self) -> None:
        """Stop reading at the next chunk; the caller has given up."""
        self._cancelled.set()

    def run(self) -> None:
        try:
            with _SECRETS.active(self.secret), httpx.Client(timeout=self.timeout_s, follow_redirects=False) as client:
                with client.stream("POST", self.url, json=self.payload, headers=self.headers) as response:
                    chunks, size = [], 0
                    for chunk in response.iter_bytes():
                        if self._cancelled.is_set():
                            return
                        size += len(chunk)
                        if size > MAX_BODY_BYTES:
                            raise _BodyTooLarge()
                        chunks.append(chunk)
                    self.reply = _Reply(response.status_code, response.reason_phrase,
                                        response.headers.get("Retry-After"), response.headers.get("Location"),
                                        b"".join(chunks))
        except Exception as exc:  # any failure goes to the caller's thread, which makes it a VLMError
            self.error = exc


def _exchange(url: str, payload: dict[str, Any], headers: Optional[dict[str, str]], timeout_s: float,
              secret: Optional[str]) -> _Reply:
    """One attempt, bounded by ``timeout_s`` [s] in all (connect, upload, headers, every chunk of the body).

    Raises:
        httpx.TimeoutException: the attempt did not end within ``timeout_s``.
        _BodyTooLarge: the body is longer than :data:`MAX_BODY_BYTES`.
        Exception: whatever httpx raised.
    """
    exchange = _Exchange(url, payload, headers, timeout_s, secret)
    exchange.start()
    exchange.join(timeout_s)
    if exchange.is_alive():
        exchange.cancel()
        raise httpx.TimeoutException("deadline")
    if exchange.error is not None:
        raise exchange.error
    return exchange.reply


def _decode_json(reply: _Reply, url: str, label: str, secret: Optional[str]) -> Any:
    try:
        text = reply.body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise VLMError(f"{label}: {url}: HTTP {reply.status} but the body is not UTF-8 "
                       f"(byte {exc.start} of {len(reply.body)})") from None
    try:
        return loads_bounded(text, "body", max_chars=None)
    except ValueError:
        raise VLMError(f"{label}: {url}: HTTP {reply.status} but the body is not JSON: "
                       f"{_body_excerpt(text, secret)!r}") from None
    except VLMError as exc:
        raise VLMError(f"{label}: {url}: HTTP {reply.status}: {exc}") from None


def _transport_problem(exc: BaseException, secret: Optional[str]) -> tuple[str, bool]:
    """(what went wrong, whether to retry) for an exception of one attempt."""
    detail = redact(f"{type(exc).__name__}: {exc}", secret)
    if isinstance(exc, httpx.ConnectError):
        return f"cannot connect ({detail})", True
    if isinstance(exc, httpx.TransportError):  # dropped or truncated connections, protocol errors
        return f"connection failed ({detail})", True
    if isinstance(exc, _BodyTooLarge):
        return f"reply body longer than {MAX_BODY_BYTES} bytes", False
    return f"request failed ({detail})", False


def post_json(
    url: str,
    payload: dict[str, Any],
    *,
    timeout_s: float,
    policy: RetryPolicy = RetryPolicy(),
    headers: Optional[dict[str, str]] = None,
    secret: Optional[str] = None,
    auth_hint: str = "",
    label: str = "vlm",
) -> Any:
    """POST ``payload`` as JSON and return the decoded JSON reply, retrying as :class:`RetryPolicy` says.

    ``timeout_s`` bounds the whole call: every attempt (connect, upload, the reply to its last byte) and
    the waits between them. A retry starts only when its wait ends before that deadline.

    Args:
        url: The endpoint.
        payload: The request body.
        timeout_s: Deadline of the whole call [s].
        policy: Retries and backoff.
        headers: Extra request headers (e.g. ``Authorization``).
        secret: A value to scrub from every message (the API key).
        auth_hint: Appended to 401/403 errors (e.g. which environment variable holds the key).
        label: Prefix of log lines and errors (the backend name).

    Returns:
        The decoded JSON body of the first 2xx reply.

    Raises:
        VLMError: a non-retryable status or failure, a reply that is not bounded UTF-8 JSON (at most
            :data:`MAX_BODY_BYTES` bytes, :data:`~dextele.vlm.parse.MAX_JSON_DEPTH` deep), or the last
            attempt failed.
    """
    deadline = time.monotonic() + timeout_s
    attempts = policy.retries + 1
    problem = ""
    for attempt in range(attempts):
        wait = policy.backoff_s * 2**attempt
        try:
            reply = _exchange(url, payload, headers, max(deadline - time.monotonic(), 1e-3), secret)
        except httpx.TimeoutException:
            problem = f"timed out after {timeout_s:g} s"
        except Exception as exc:  # every other failure of the exchange becomes a VLMError too
            problem, retry = _transport_problem(exc, secret)
            if not retry:
                raise VLMError(f"{label}: {url}: {problem} (not retried)") from None
        else:
            status = reply.status
            if 200 <= status < 300:
                return _decode_json(reply, url, label, secret)
            excerpt = _body_excerpt(reply.body.decode("utf-8", errors="replace"), secret)
            problem = f"HTTP {status} {reply.reason}" + (f": {excerpt}" if excerpt else "")
            if status != 429 and status < 500:
                if status in (401, 403) and auth_hint:
                    problem += f"; {auth_hint}"
                if 300 <= status < 400:
                    where = redact(reply.location or "no Location header", secret)[:200]
                    problem += f"; redirects are not followed (the key would travel along): set base_url to {where!r}"
                raise VLMError(f"{label}: {url}: {problem} (not retried)")
            asked = retry_after_s(reply.retry_after)
            if asked is not None:
                if asked > policy.max_wait_s:
                    raise VLMError(f"{label}: {url}: {problem}; the server asks to retry after {asked:g} s, "
                                   f"longer than max_wait_s {policy.max_wait_s:g} s")
                wait = asked
        if attempt + 1 < attempts:
            wait = min(wait, policy.max_wait_s)
            left = deadline - time.monotonic()
            if wait >= left:
                if left > 0:
                    problem += f"; no time left for a retry within timeout_s {timeout_s:g} s"
                attempts = attempt + 1
                break
            log.warning("%s: %s: %s; retrying in %.2f s (attempt %d of %d)",
                        label, url, problem, wait, attempt + 2, attempts)
            time.sleep(wait)
    raise VLMError(f"{label}: {url}: {problem} (after {attempts} attempt{'s' if attempts > 1 else ''})")
