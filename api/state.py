"""Per-app state (settings, sessions, caches, limiter) and the helpers views use to reach it: the caller of a
write (:func:`current_caller`, a key is required) and of a read (:func:`current_principal`, None when anonymous),
both :class:`service.access.Principal` values that ``service.access`` checks against a dataset."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import wraps

from flask import current_app, g, request
from sqlalchemy.orm import Session, sessionmaker

from api.auth import Caller, MemoryRateLimiter, RateState, RedisRateLimiter, authenticate
from api.problems import Problem
from service.config import Settings
from service.neighbors import NeighborIndex
from service.storage.db import unit_of_work

EXTENSION = "scalescope"


@dataclass
class ApiState:
    settings: Settings
    sessions: sessionmaker[Session]
    index: NeighborIndex
    limiter: MemoryRateLimiter | RedisRateLimiter
    read_limiter: MemoryRateLimiter | RedisRateLimiter


def state() -> ApiState:
    return current_app.extensions[EXTENSION]


def settings() -> Settings:
    return state().settings


def db():
    """One unit of work for a view: commit on success, roll back on any exception (including a Problem)."""
    return unit_of_work(state().sessions)


def current_caller() -> Caller:
    """Authenticate the request's bearer key (once per request)."""
    caller = g.get("caller")
    if caller is None:
        with db() as session:
            caller = authenticate(session, settings(), request.headers.get("Authorization"))
        g.caller = caller
    return caller


def current_principal() -> Caller | None:
    """Who a read is for: the request's key when it sends one (a wrong key is a 401, as for a write), else None:
    an anonymous reader (``service.access``: team datasets only), which only gets here when reads are open."""
    if g.get("caller") is not None or request.headers.get("Authorization") or settings().read_requires_key:
        return current_caller()
    return None


def key_required(func: Callable) -> Callable:
    """Views that write: a valid, unrevoked key before anything else (so a bad body without a key is a 401)."""

    @wraps(func)
    def wrapper(*args, **kwargs):
        current_caller()
        return func(*args, **kwargs)

    return wrapper


def rate_limit_uploads(n_files: int) -> None:
    """Count ``n_files`` uploads against the caller's per-minute budget; 429 with Retry-After when over."""
    caller = current_caller()
    wait = state().limiter.hit(caller.name, n_files)
    if wait is not None:
        limit = settings().upload_rate_per_minute
        raise Problem(429, f"upload rate limit of {limit} files per minute for key {caller.name!r} reached; "
                           f"retry in {wait:.1f} s", code="rate_limited",
                      headers={"Retry-After": str(max(1, int(wait + 0.999)))})


def read_identity() -> str:
    """Whom a read counts against: the key when reads need one, else the client address."""
    if settings().read_requires_key:
        return "key:" + current_caller().name
    return "addr:" + (request.remote_addr or "unknown")


def rate_limit_reads(n: int = 1) -> None:
    """Count ``n`` reads now; 429 with Retry-After when over. The latest state goes into ``RateLimit-*``."""
    if n <= 0:
        return
    rate: RateState = state().read_limiter.check(read_identity(), n)
    g.read_rate = rate
    if not rate.allowed:
        raise Problem(429, f"read rate limit of {rate.limit} per minute reached; retry in {rate.reset:.1f} s",
                      code="rate_limited", headers=rate_headers(rate) | {"Retry-After": str(rate.retry_after)})


def rate_headers(rate: RateState) -> dict[str, str]:
    """IETF draft RateLimit header fields (limit, remaining, seconds to reset, and the policy)."""
    window = int(state().read_limiter.window)
    return {"RateLimit-Limit": str(rate.limit), "RateLimit-Remaining": str(rate.remaining),
            "RateLimit-Reset": str(max(0, int(rate.reset + 0.999))), "RateLimit-Policy": f"{rate.limit};w={window}"}
