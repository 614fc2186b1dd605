"""What a URL shows in logs, errors and stats: no ``user:password`` part, and its query's values as ``***``.

A robot or a platform that wants a key in the URL (``?api_key=${KEY}``, ``https://fm:${PW}@host``) gets
the URL as written; everything a person reads shows :func:`shown_url`, and a library's own message about
the URL (requests and urllib3 repeat it) goes through :func:`scrubbed` first.
"""

from __future__ import annotations

from urllib.parse import unquote, urlsplit, urlunsplit

__all__ = ["MIN_HIDDEN", "scrubbed", "shown_url"]

MIN_HIDDEN = 4
"""Shortest query value :func:`scrubbed` masks on its own."""


def shown_url(url: str) -> str:
    """``url`` without its user information and with the value of every query parameter as ``***``."""
    parts = urlsplit(url)
    query = _masked(parts.query)
    if parts.username is None and parts.password is None and query == parts.query:
        return url
    return urlunsplit((parts.scheme, parts.netloc.rpartition("@")[2], parts.path, query, parts.fragment))


def scrubbed(text: str, url: str) -> str:
    """``text`` with the parts of ``url`` that :func:`shown_url` hides masked wherever they appear, as sent
    or percent-decoded: its query, its password, and each query value of :data:`MIN_HIDDEN` characters or
    more on its own (shorter ones, ``v=2``, would mask every such digit in the text)."""
    parts = urlsplit(url)
    hidden = [(parts.query, _masked(parts.query)), (parts.password or "", "***")]
    hidden += [(v, "***") for _, _, v in (p.partition("=") for p in parts.query.split("&")) if len(v) >= MIN_HIDDEN]
    for secret, shown in hidden:
        if secret:
            text = text.replace(secret, shown).replace(unquote(secret), shown)
    return text


def _masked(query: str) -> str:
    if not query:
        return ""
    return "&".join(f"{k}=***" if sep else k for k, sep, _ in (p.partition("=") for p in query.split("&")))
