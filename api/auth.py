"""API keys (stored as sha256, compared in constant time) and the per-key upload rate limit.

Keys are created by ``scalescope apikey create`` (``service.storage.repository.create_api_key``: ``ss_`` + 256
random bits, shown once); the ``api_keys`` table keeps only their sha256 hex and an 8-character ``prefix``.
Keys from ``SCALESCOPE_API_KEYS`` (settings.api_keys) are accepted too, hashed on use and never stored; they act
as ``admin`` without a stored identity (the operator's keys: datasets they create belong to the operator).
The caller is a :class:`service.access.Principal` (name, role, key id); ``service.access`` holds the rules.
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass

from sqlalchemy.orm import Session

from api.problems import Problem
from service.access import Principal
from service.config import Settings
from service.storage import repository as repo

log = logging.getLogger("api.auth")


hash_key = repo.hash_api_key  # sha256 hex of the plaintext key: the only form that is stored


Caller = Principal  # who made an authenticated request: key name (``env:<prefix>`` for environment keys), role, id


def authenticate(session: Session, settings: Settings, header: str | None) -> Caller:
    """The caller behind ``Authorization: Bearer <key>``, or a 401 problem saying what is wrong."""
    challenge = {"WWW-Authenticate": 'Bearer realm="scalescope"'}
    if not header:
        raise Problem(401, "this operation needs an API key: send 'Authorization: Bearer <key>'",
                      code="missing_api_key", headers=challenge)
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise Problem(401, "the Authorization header must be 'Bearer <key>'", code="malformed_authorization",
                      headers=challenge)
    digest = hash_key(token)
    for env_key in settings.api_keys:
        if hmac.compare_digest(hash_key(env_key), digest):
            return Caller(f"env:{env_key[:8]}", "admin", None)
    row = repo.get_api_key_by_hash(session, digest)
    # The lookup is by hash (a preimage is needed to exploit its timing); confirm in constant time anyway.
    if row is None or not hmac.compare_digest(row.key_hash, digest):
        raise Problem(401, "invalid API key", code="invalid_api_key", headers=challenge)
    if row.revoked_at is not None:
        raise Problem(401, "this API key has been revoked", code="revoked_api_key", headers=challenge)
    return Caller(row.name, row.role, row.id)


@dataclass(frozen=True)
class RateState:
    """One rate-limit decision: allowed or not, the limit, what remains, seconds until a slot frees up."""

    allowed: bool
    limit: int
    remaining: int
    reset: float

    @property
    def retry_after(self) -> int:
        return max(1, int(self.reset + 0.999))


class _RateLimiter:
    """What both limiters share: ``hit`` on top of their ``check``."""

    def check(self, identity: str, n: int = 1) -> RateState:
        raise NotImplementedError

    def hit(self, identity: str, n: int = 1) -> float | None:
        """Record ``n`` events now; ``None`` if allowed, else the seconds to wait (nothing recorded)."""
        rate = self.check(identity, n)
        return None if rate.allowed else rate.reset


class MemoryRateLimiter(_RateLimiter):
    """Sliding window of ``limit`` events per ``window`` seconds per identity, inside one process."""

    def __init__(self, limit: int, window: float = 60.0, name: str = "upload"):
        self.limit = limit
        self.window = window
        self._events: dict[str, deque[float]] = {}
        self._lock = threading.Lock()
        self._last_sweep = time.monotonic()

    def _sweep(self, now: float) -> None:
        # An identity is only pruned when it hits again, so one that stopped uploading would keep its deque
        # forever: once per window, forget every identity whose events have all expired (O(identities)).
        if now - self._last_sweep < self.window:
            return
        self._last_sweep = now
        for identity in [i for i, events in self._events.items() if not events or events[-1] <= now - self.window]:
            del self._events[identity]

    def check(self, identity: str, n: int = 1) -> RateState:
        """Record ``n`` events now if they fit; the decision with what remains (nothing recorded if refused)."""
        now = time.monotonic()
        with self._lock:
            self._sweep(now)
            events = self._events.setdefault(identity, deque())
            while events and events[0] <= now - self.window:
                events.popleft()
            allowed = len(events) + n <= self.limit
            if allowed:
                events.extend([now] * n)
            oldest = events[0] if events else now
            return RateState(allowed, self.limit, max(0, self.limit - len(events)),
                             max(oldest + self.window - now, 0.001))


MAX_RESERVE = 50  # events reserved per Redis round trip at most


class RedisRateLimiter(_RateLimiter):
    """The same sliding window in a Redis sorted set, shared by every gunicorn worker and API replica.

    ``reserve`` > 0 (reads): a process that calls Redis takes up to ``reserve`` events more than it needs while
    they fit, and spends them locally until they run out or leave the window (one Redis round trip per
    ``reserve + 1`` reads instead of one per read). Every admitted event was counted in Redis when it was
    reserved, so nothing is admitted over the limit; an identity loses at most ``reserve`` unused slots per
    process, and ``remaining`` is the count Redis reported at the last reservation less what was spent since.
    """

    def __init__(self, url: str, limit: int, window: float = 60.0, name: str = "upload", reserve: int = 0):
        import redis

        self.limit = limit
        self.window = window
        self.name = name
        self.reserve = min(int(reserve), MAX_RESERVE)  # one ZADD per event in the script: keep it short
        self._redis = redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=2)
        self._script = self._redis.register_script(_SLIDING_WINDOW_LUA)
        self._fallback = MemoryRateLimiter(limit, window, name)
        self._held: dict[str, list[float]] = {}  # identity -> [events left, expiry (monotonic), remaining, reset at]
        self._lock = threading.Lock()

    def check(self, identity: str, n: int = 1) -> RateState:
        import redis

        now = time.monotonic()
        if self.reserve:
            with self._lock:
                held = self._held.get(identity)
                if held is not None and held[1] > now and held[0] >= n:
                    held[0] -= n
                    held[2] = max(0, held[2] - n)
                    return RateState(True, self.limit, int(held[2]), max(held[3] - now, 0.001))
        try:
            allowed, count, reset, taken = self._script(
                keys=[f"scalescope:ratelimit:{self.name}:{identity}"],
                args=[time.time(), self.window, self.limit, n, secrets.token_hex(8), n + self.reserve],
            )
        except redis.RedisError as exc:  # the limit must not take the API down with the broker
            log.warning("rate limit falls back to this process: %s", exc)
            return self._fallback.check(identity, n)
        remaining = max(0, self.limit - int(count))
        reset = max(float(reset), 0.001)
        if self.reserve and int(allowed):
            with self._lock:
                if len(self._held) > 10_000:  # identities come and go: forget the expired ones
                    self._held = {i: h for i, h in self._held.items() if h[1] > now}
                self._held[identity] = [int(taken) - n, now + self.window, remaining + int(taken) - n, now + reset]
            remaining += int(taken) - n  # slots this process holds are still the caller's
        return RateState(bool(int(allowed)), self.limit, remaining, reset)


# Check and record atomically in Redis, so that concurrent workers cannot both pass the last slot.
_SLIDING_WINDOW_LUA = """
local key = KEYS[1]
local now, window, limit, n = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4])
local want = tonumber(ARGV[6] or ARGV[4])
redis.call('ZREMRANGEBYSCORE', key, '-inf', now - window)
local count = redis.call('ZCARD', key)
local allowed = 0
local take = 0
if count + n <= limit then
  take = math.min(want, limit - count)
  for i = 1, take do redis.call('ZADD', key, now, ARGV[5] .. ':' .. i) end
  redis.call('EXPIRE', key, math.ceil(window) + 1)
  count = count + take
  allowed = 1
end
local oldest = redis.call('ZRANGE', key, 0, 0, 'WITHSCORES')
local first = now
if oldest[2] then first = tonumber(oldest[2]) end
return {allowed, count, tostring(first + window - now), take}
"""


def make_rate_limiter(settings: Settings, name: str = "upload") -> MemoryRateLimiter | RedisRateLimiter:
    """Redis-backed when the broker is Redis (shared across processes), else per process.

    ``name``: ``upload`` (per key, ``upload_rate_per_minute``) or ``read`` (``read_rate_per_minute``).
    """
    limit = settings.upload_rate_per_minute if name == "upload" else settings.read_rate_per_minute
    url = settings.broker_url or ""
    if url.startswith(("redis://", "rediss://", "unix://")):
        # reads are many: reserve 1% of the budget (at most MAX_RESERVE) per round trip
        return RedisRateLimiter(url, limit, name=name, reserve=limit // 100 if name == "read" else 0)
    return MemoryRateLimiter(limit, name=name)
