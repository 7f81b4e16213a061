"""The ``openai`` backend: any OpenAI-compatible ``POST {base_url}/chat/completions`` endpoint.

Known servers (``base_url`` / ``model`` / ``api_key_env``):

* OpenAI: ``https://api.openai.com/v1`` / e.g. ``gpt-4o-mini`` / ``OPENAI_API_KEY``.
* Volcengine Ark, serving Doubao as in the DexTele paper: ``https://ark.cn-beijing.volces.com/api/v3`` /
  ``doubao-seed-1-6-vision-250815`` (or your ``ep-...`` endpoint id) / ``ARK_API_KEY``. Doubao Seed 1.6
  thinks before answering unless told not to: ``extra_body: {thinking: {type: disabled}}`` makes it faster.
* vLLM (``vllm serve MODEL``): ``http://127.0.0.1:8000/v1`` / the served model / any (no key needed).
* LM Studio: ``http://127.0.0.1:1234/v1`` / the loaded model / any (no key needed).

The API key is read from the environment variable NAMED by ``api_key_env`` at each request, stripped of
surrounding whitespace, and sent as ``Authorization: Bearer ...``; it is never stored on the backend, logged,
or put into errors or ``raw`` (every error of :meth:`OpenAIBackend.ask` passes through
:func:`~dextele.vlm.http.redact`). A key with non-ASCII or control characters is refused without being shown
(:func:`~dextele.vlm.http.api_key_from_env`), and so is an ``api_key_env`` that looks like a key rather than a
variable name (:func:`~dextele.vlm.http.looks_like_env_name`). When the variable is unset no
``Authorization`` header is sent (local servers need none). The image goes as
a base64 PNG ``data:`` URL in an ``image_url`` content part.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, ClassVar, Optional

import numpy as np
from pydantic import Field, field_validator

from dextele import hookimpl
from dextele.errors import VLMError
from dextele.vlm.base import ForceEstimate, GraspContext, VLMBackend
from dextele.vlm.http import HTTPOptions, api_key_from_env, looks_like_env_name, post_json, redact
from dextele.vlm.image import png_data_url
from dextele.vlm.parse import parse_reply
from dextele.vlm.prompt import REPLY_SCHEMA, SYSTEM_PROMPT, build_prompt

log = logging.getLogger("dextele.vlm")

ARK_BASE_URL = "https://ark.cn-beijing.volces.com/api/v3"
"""Volcengine Ark's OpenAI-compatible API root (region cn-beijing)."""
ARK_MODEL = "doubao-seed-1-6-vision-250815"
"""The Doubao vision model the DexTele paper used."""


class OpenAIOptions(HTTPOptions):
    """Options of the ``openai`` backend (see :class:`~dextele.vlm.http.HTTPOptions` for the common ones).

    Attributes:
        api_key_env: NAME of the environment variable holding the API key (the key itself is never an option).
        max_tokens: Upper bound on the reply length [tokens].
        json_mode: Send ``response_format`` with the reply's JSON schema (servers that support it).
        extra_body: Extra top-level request fields, e.g. ``{"thinking": {"type": "disabled"}}`` for Ark.
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o-mini"
    api_key_env: str = "OPENAI_API_KEY"
    max_tokens: int = Field(300, gt=0)
    json_mode: bool = False
    extra_body: dict[str, Any] = Field(default_factory=dict)

    hidden_values: ClassVar[frozenset[str]] = frozenset({"api_key_env"})

    @field_validator("api_key_env")
    @classmethod
    def _env_name(cls, value: str) -> str:
        if not looks_like_env_name(value):
            raise ValueError("looks like a key; pass the NAME of an environment variable that holds the key "
                             "(letters, digits, _; e.g. OPENAI_API_KEY)")
        return value


def _message_text(data: Any, url: str) -> str:
    try:
        content = data["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise VLMError(f"openai: {url}: reply has no choices[0].message.content") from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(part["text"] for part in content
                          if isinstance(part, dict) and isinstance(part.get("text"), str))
    if not isinstance(content, str) or not content.strip():
        raise VLMError(f"openai: {url}: reply content is empty")
    return content


class OpenAIBackend(VLMBackend):
    """An OpenAI-compatible chat-completions server (OpenAI, Volcengine Ark/Doubao, vLLM, LM Studio)."""

    name = "openai"
    Options = OpenAIOptions

    @property
    def url(self) -> str:
        """The chat-completions endpoint."""
        return f"{self.options.base_url}/chat/completions"

    def payload(self, image: np.ndarray, context: GraspContext) -> dict[str, Any]:
        """The request body (no credentials in it).

        Args:
            image: [H, W, 3] uint8 RGB.
            context: The grasp context.
        """
        opts = self.options
        body: dict[str, Any] = {
            "model": opts.model,
            "messages": [
                {"role": "system", "content": SYSTEM_PROMPT},
                {"role": "user", "content": [
                    {"type": "text", "text": build_prompt(context)},
                    {"type": "image_url", "image_url": {"url": png_data_url(image, opts.max_image_side)}},
                ]},
            ],
            "temperature": opts.temperature,
            "max_tokens": opts.max_tokens,
        }
        if opts.json_mode:
            body["response_format"] = {"type": "json_schema",
                                       "json_schema": {"name": "grip_force", "schema": REPLY_SCHEMA}}
        body.update(opts.extra_body)
        return body

    def ask(self, image: np.ndarray, context: GraspContext) -> ForceEstimate:
        """Send the image and prompt; parse the reply (see :func:`dextele.vlm.parse.parse_reply`).

        Raises:
            VLMError: the server failed (after retries) or its reply is unusable.
            APIKeyError: the key's variable holds something that cannot be sent as a key.
        """
        start = time.perf_counter()
        body = self.payload(image, context)
        key: Optional[str] = api_key_from_env(self.options.api_key_env)
        try:
            estimate = self._ask(body, key, context)
        except VLMError as exc:  # the safety net: whatever built the message, the key leaves as ***
            raise VLMError(redact(str(exc), key)) from None
        latency = time.perf_counter() - start
        log.info("openai: %s -> %s %g g in %.3f s", self.options.model, estimate.category, estimate.force_g, latency)
        return dataclasses.replace(estimate, latency_s=latency)

    def _ask(self, body: dict[str, Any], key: Optional[str], context: GraspContext) -> ForceEstimate:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        state = "is set" if key else "is not set"
        data = post_json(
            self.url, body, timeout_s=self.options.timeout_s, policy=self.options.policy(), headers=headers,
            secret=key, auth_hint=f"check the API key in ${self.options.api_key_env} (it {state})",
            label=self.name,
        )
        text = redact(_message_text(data, self.url), key)
        try:
            return parse_reply(text, context)
        except VLMError as exc:
            raise VLMError(f"openai: {self.url}: model {self.options.model!r}: {exc}") from None


@hookimpl
def dextele_vlm_backends() -> dict[str, type]:
    """The ``openai`` backend."""
    return {"openai": OpenAIBackend}
