"""RFC 8288 ``Link`` headers for the API's lists (keyset and page-number pagination)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar
from urllib.parse import urlencode

from flask import request


def link_header(links: dict[str, dict[str, Any]]) -> dict[str, str]:
    """``{"Link": '<url>; rel="next", ...'}`` for ``{rel: query parameters}`` on the current path (empty: no header).

    The parameters replace the request's own query arguments of the same name; the others are kept, so every
    filter of the request carries over to the next page.
    """
    parts = []
    for rel, params in links.items():
        query = {k: v for k, v in request.args.items() if k not in params} | params
        query = {k: v for k, v in query.items() if v is not None}
        parts.append(f'<{request.base_url}?{urlencode(query)}>; rel="{rel}"')
    return {"Link": ", ".join(parts)} if parts else {}


Row = TypeVar("Row")


def keyset_page(rows: Sequence[Row], limit: int | None, key: Callable[[Row], int]) -> tuple[list[Row], int | None]:
    """The page and the ``after`` of the next one (None on the last page, or without a ``limit``).

    ``rows`` are fetched with ``limit + 1`` (:func:`fetch_limit`): the one extra row says whether a next page
    exists without a COUNT; ``key`` is the keyset position of a row (the next page starts after the last one).
    """
    if limit is None or len(rows) <= limit:
        return list(rows), None
    page = list(rows[:limit])
    return page, key(page[-1])


def fetch_limit(limit: int | None) -> int | None:
    """How many rows to fetch for a keyset page of ``limit`` (one more; None: every row)."""
    return None if limit is None else limit + 1


def keyset_links(next_after: int | None, limit: int) -> dict[str, str]:
    """The ``next`` link of a keyset page (none on the last page). Keyset pages never restart from a page number:
    ``after`` is the last key of this page."""
    return link_header({"next": {"after": next_after, "limit": limit, "page": None, "per_page": None}}
                       if next_after is not None else {})


def page_links(page: int, per_page: int, total: int) -> dict[str, str]:
    """``first``/``prev``/``next``/``last`` links of a page-number page."""
    last = max(1, -(-total // per_page))
    links: dict[str, dict[str, Any]] = {"first": {"page": 1, "per_page": per_page}}
    if page > 1:
        links["prev"] = {"page": min(page - 1, last), "per_page": per_page}
    if page < last:
        links["next"] = {"page": page + 1, "per_page": per_page}
    links["last"] = {"page": last, "per_page": per_page}
    return link_header(links)
