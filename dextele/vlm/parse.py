"""Turning a model's reply text into a :class:`~dextele.vlm.base.ForceEstimate`.

Models wrap JSON in code fences or prose despite being told not to, so :func:`find_json_object` looks for
the object in three ways (the whole text, a fenced block, the first ``{...}`` that decodes). What it finds
must then meet the contract (:func:`parse_reply`): a non-empty ``category``, a finite positive ``force_g``
and a ``confidence`` in [0, 1]; otherwise a :class:`~dextele.errors.VLMError` says what is wrong.

Replies are bounded before any JSON is decoded: at most :data:`MAX_REPLY_CHARS` characters and
:data:`MAX_JSON_DEPTH` levels of nesting (:func:`loads_bounded`, also used for the HTTP body), so a hostile
or broken server cannot exhaust the stack or the CPU.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any, Optional

from dextele.errors import VLMError
from dextele.io import json_depth
from dextele.vlm.base import ForceEstimate, GraspContext
from dextele.vlm.prompt import REPLY_FIELDS

_FENCE = re.compile(r"```[ \t]*(?:json|JSON)?[ \t]*\n?(.*?)```", re.DOTALL)
_EXPECTED = '{"category": str, "force_g": number, "confidence": number}'

MAX_REPLY_CHARS = 65536
"""Longest reply text parsed [characters] (a grip-force answer is well under 1 kB)."""
MAX_JSON_DEPTH = 32
"""Deepest nesting of ``[`` / ``{`` accepted in a reply or an HTTP body (the reply object is 1 deep, the
OpenAI envelope 4)."""



def _excerpt(text: str, n: int = 120) -> str:
    flat = " ".join(text.split())
    return repr(flat if len(flat) <= n else flat[: n - 3] + "...")


def check_json_bounds(text: str, what: str, max_chars: Optional[int] = MAX_REPLY_CHARS) -> None:
    """Refuse ``text`` before decoding when it is longer than ``max_chars`` or nests deeper than
    :data:`MAX_JSON_DEPTH`.

    Args:
        text: What is about to be decoded.
        what: Names it in the message (e.g. ``"reply"``).
        max_chars: Length limit [characters]; None for none (the caller bounded the size already).

    Raises:
        VLMError: too long or too deep, saying which and the limit.
    """
    if max_chars is not None and len(text) > max_chars:
        raise VLMError(f"{what} is {len(text)} characters long, more than the {max_chars} accepted: "
                       f"{_excerpt(text)}")
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise VLMError(f"{what} nests brackets {depth} deep, more than the {MAX_JSON_DEPTH} accepted")


def loads_bounded(text: str, what: str, max_chars: Optional[int] = MAX_REPLY_CHARS) -> Any:
    """``json.loads(text)`` after :func:`check_json_bounds`.

    Args:
        text: The JSON text.
        what: Names it in messages.
        max_chars: Length limit [characters]; None for none.

    Returns:
        The decoded value.

    Raises:
        VLMError: too long or too deep.
        ValueError: not JSON (as from :func:`json.loads`).
    """
    check_json_bounds(text, what, max_chars)
    return _decoded(json.loads, text)


def _decoded(decode, *args):
    try:
        return decode(*args)
    except RecursionError:  # nesting the depth scan could not see (a stray quote in prose before it)
        raise VLMError(f"JSON nested too deep to decode; at most {MAX_JSON_DEPTH} levels are accepted") from None


def find_json_object(text: str) -> dict[str, Any]:
    """The JSON object in a reply, tolerating code fences and prose around it.

    Tried in order: the whole text; each fenced block (```json ... ```); every ``{`` in the text, decoding
    from there. Among the objects found, the first holding any of the reply fields wins, else the first.

    Args:
        text: The model's reply.

    Returns:
        The decoded object.

    Raises:
        VLMError: no JSON object in the text, or the text is longer than :data:`MAX_REPLY_CHARS` or nests
            deeper than :data:`MAX_JSON_DEPTH`.
    """
    check_json_bounds(text, "reply")
    candidates: list[dict] = []
    stripped = text.strip()
    try:
        whole = _decoded(json.loads, stripped)
    except ValueError:
        whole = None
    if isinstance(whole, dict):
        return whole
    for block in _FENCE.findall(text):
        try:
            value = _decoded(json.loads, block.strip())
        except ValueError:
            continue
        if isinstance(value, dict):
            candidates.append(value)
    decoder = json.JSONDecoder()
    for match in re.finditer(r"\{", text):
        try:
            value, _ = _decoded(decoder.raw_decode, text, match.start())
        except ValueError:
            continue
        if isinstance(value, dict):
            candidates.append(value)
    for value in candidates:
        if any(key in value for key in REPLY_FIELDS):
            return value
    if candidates:
        return candidates[0]
    raise VLMError(f"reply holds no JSON object: {_excerpt(text)}; expected {_EXPECTED}")


def _number(obj: dict, key: str) -> float:
    value = obj[key]
    if isinstance(value, bool):
        raise VLMError(f"reply field {key}: {value!r} is not a number; expected {_EXPECTED}")
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            raise VLMError(f"reply field {key}: {value!r} is not a number; expected {_EXPECTED}") from None
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise VLMError(f"reply field {key}: {value!r} is not a finite number; expected {_EXPECTED}")
    return float(value)


def clamp_force(force_g: float, context: GraspContext) -> tuple[float, str]:
    """Clamp a force into the context's range.

    Args:
        force_g: The requested force [g].
        context: Holds ``force_range_g`` (min, max) [g].

    Returns:
        (force [g] within the range, a note saying what was clamped or an empty string).
    """
    lo, hi = context.force_range_g
    clamped = min(max(force_g, lo), hi)
    if clamped == force_g:
        return force_g, ""
    return clamped, f"force {force_g:g} g clamped to {clamped:g} g (the hand's range is {lo:g}-{hi:g} g)"


def parse_reply(text: str, context: GraspContext) -> ForceEstimate:
    """Check a reply against the contract and clamp its force into the hand's range.

    A confidence above 1 and at most 100 is read as a percentage (with a note).

    Args:
        text: The model's reply text.
        context: The grasp context (its force range [g] bounds the result).

    Returns:
        The estimate, ``raw`` set to ``text``; ``note`` says what was clamped or reinterpreted.

    Raises:
        VLMError: no JSON object, a missing field, an empty category, a non-numeric or non-positive force,
            or a confidence outside [0, 100].
    """
    obj = find_json_object(text)
    missing = [key for key in REPLY_FIELDS if key not in obj]
    if missing:
        raise VLMError(
            f"reply JSON lacks field(s) {', '.join(missing)}: {_excerpt(json.dumps(obj))}; expected {_EXPECTED}"
        )
    category = obj["category"]
    if not isinstance(category, str) or not category.strip():
        raise VLMError(f"reply field category: {category!r} is not a non-empty string; expected {_EXPECTED}")
    force_g = _number(obj, "force_g")
    if force_g <= 0:
        raise VLMError(f"reply field force_g: {obj['force_g']!r} is not positive; expected a force in grams > 0")
    confidence = _number(obj, "confidence")
    notes = []
    if confidence < 0 or confidence > 100:
        raise VLMError(f"reply field confidence: {obj['confidence']!r} is outside [0, 1]")
    if confidence > 1:
        notes.append(f"confidence {confidence:g} read as a percentage")
        confidence /= 100.0
    force_g, clamp_note = clamp_force(force_g, context)
    if clamp_note:
        notes.append(clamp_note)
    return ForceEstimate(category=category.strip(), force_g=force_g, confidence=confidence, raw=text,
                         note="; ".join(notes))
