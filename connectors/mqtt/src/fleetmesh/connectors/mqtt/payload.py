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

Decoder = Callable[[bytes], Any]
"""``decode(payload) -> document``; raises PayloadDecodeError."""


def _preview(payload: bytes, limit: int = 60) -> str:
    text = payload[:limit].decode("utf-8", "replace")
    return repr(text + ("..." if len(payload) > limit else ""))


def make_decoder(fmt: PayloadFormat, max_payload: int) -> Decoder:
    """Compile a decoder for ``fmt``: JSON, or the named groups of a regex over text or bytes."""
    if fmt.format == "json":
        fast = orjson.loads

        def decode_json(payload: bytes) -> Any:
            if len(payload) > max_payload:
                raise PayloadDecodeError(f"payload of {len(payload)} bytes exceeds {max_payload}", "too_large")
            try:
                return fast(payload)
            except orjson.JSONDecodeError:
                pass
            try:  # the stdlib also takes NaN and Infinity, and words its errors better
                return json.loads(payload)
            except (ValueError, UnicodeDecodeError) as exc:
                raise PayloadDecodeError(f"not JSON ({exc}): {_preview(payload)}", "bad_json") from None

        return decode_json

    encoding = fmt.encoding
    if fmt.format == "bytes":
        assert fmt.pattern is not None
        bregex = re.compile(fmt.pattern.encode("latin-1"), re.DOTALL)

        def decode_bytes(payload: bytes) -> Any:
            if len(payload) > max_payload:
                raise PayloadDecodeError(f"payload of {len(payload)} bytes exceeds {max_payload}", "too_large")
            m = bregex.search(payload)
            if m is None:
                raise PayloadDecodeError(f"no match for the pattern: {payload[:40].hex()}", "no_match")
            return {k: (v.decode("latin-1") if v is not None else None) for k, v in m.groupdict().items()}

        return decode_bytes

    regex = re.compile(fmt.pattern) if fmt.pattern is not None else None

    def decode_text(payload: bytes) -> Any:
        if len(payload) > max_payload:
            raise PayloadDecodeError(f"payload of {len(payload)} bytes exceeds {max_payload}", "too_large")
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
