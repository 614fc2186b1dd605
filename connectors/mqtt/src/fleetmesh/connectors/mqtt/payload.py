"""Payload decoders: bytes off the wire into the source document a mapping reads."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from typing import Any

import orjson

from fleetmesh.connectors.mqtt.config import PayloadFormat
from fleetmesh.connectors.mqtt.errors import PayloadDecodeError

__all__ = ["Decoder", "make_decoder"]

Decoder = Callable[..., Any]
"""``decode(payload, size=None) -> document``; raises PayloadDecodeError. ``size`` is the payload's
length when it was dropped unread (too long to buffer, see ``Incoming.oversize``)."""


def _preview(payload: bytes, limit: int = 60) -> str:
    text = payload[:limit].decode("utf-8", "replace")
    return repr(text + ("..." if len(payload) > limit else ""))


def _is_text(doc: Any) -> bool:
    """Whether every string of a document is Unicode text. The stdlib takes lone surrogates (the escape
    ``"\\ud800"``, valid JSON, or their raw bytes), which no JSON can be made of again: the bus message
    would fail as it is written (orjson refuses them)."""
    stack = [doc]
    while stack:
        value = stack.pop()
        if isinstance(value, str):
            try:
                value.encode()
            except UnicodeEncodeError:
                return False
        elif isinstance(value, dict):
            stack.extend(value)
            stack.extend(value.values())
        elif isinstance(value, list):
            stack.extend(value)
    return True


def make_decoder(fmt: PayloadFormat, max_payload: int) -> Decoder:
    """Compile a decoder for ``fmt``: JSON, or the named groups of a regex over text or bytes;
    a payload longer than ``max_payload`` is ``too_large``."""
    parse = _parser(fmt)

    def decode(payload: bytes, size: int | None = None) -> Any:
        n = len(payload) if size is None else size
        if n > max_payload:
            raise PayloadDecodeError(f"payload of {n} bytes exceeds {max_payload}", "too_large")
        return parse(payload)

    return decode


def _parser(fmt: PayloadFormat) -> Callable[[bytes], Any]:
    if fmt.format == "json":
        fast = orjson.loads

        def decode_json(payload: bytes) -> Any:
            try:
                return fast(payload)
            except orjson.JSONDecodeError:
                pass
            try:  # the stdlib also takes NaN and Infinity, and words its errors better
                doc = json.loads(payload)
            except (ValueError, UnicodeDecodeError) as exc:
                raise PayloadDecodeError(f"not JSON ({exc}): {_preview(payload)}", "bad_json") from None
            except RecursionError:  # orjson stops at 1024 levels; the stdlib runs out of stack
                raise PayloadDecodeError(f"JSON nested too deeply: {_preview(payload)}", "too_deep") from None
            if not _is_text(doc):
                raise PayloadDecodeError(f"not JSON text (a lone surrogate): {_preview(payload)}", "bad_json")
            return doc

        return decode_json

    encoding = fmt.encoding
    if fmt.format == "bytes":
        assert fmt.pattern is not None
        bregex = re.compile(fmt.pattern.encode("latin-1"), re.DOTALL)

        def decode_bytes(payload: bytes) -> Any:
            m = bregex.search(payload)
            if m is None:
                raise PayloadDecodeError(f"no match for the pattern: {payload[:40].hex()}", "no_match")
            return {k: (v.decode("latin-1") if v is not None else None) for k, v in m.groupdict().items()}

        return decode_bytes

    regex = re.compile(fmt.pattern) if fmt.pattern is not None else None

    def decode_text(payload: bytes) -> Any:
        try:
            text = payload.decode(encoding).strip()
        except UnicodeDecodeError as exc:
            raise PayloadDecodeError(f"not {encoding} text ({exc})", "bad_text") from None
        if regex is None:
            return {"value": text}
        m = regex.search(text)
        if m is None:
            raise PayloadDecodeError(f"no match for the pattern: {_preview(payload)}", "no_match")
        return m.groupdict()

    return decode_text
