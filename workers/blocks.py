"""Retrieval of large collections in query blocks spread over Celery workers (issue 7, item 4).

Leave-one-out retrieval is embarrassingly parallel over queries: the AP of a query needs the whole descriptor
matrix but no other query. So the queries are cut into blocks of ``block_size`` rows; one Celery task per block
(a ``group``) computes, for every *variant* of the descriptors (the full matrix and each masked one: the
saliency stage's 1 + T rankings), the per-query AP of its block with ``service.retrieval.evaluate(...,
query_mask=block)``; the caller reduces the blocks into (V, N) APs and the V mAPs.

Data path (Redis, the project's broker): the (N, D) matrix and the (N,) class codes are written ONCE under a job
key (raw float64 / int64 bytes, expiring), never inside task messages (a 10,000 x 64 matrix is 5 MB; 20 messages
carrying it would be 100 MB of JSON). Each worker process reads them once per job and keeps them while the job
lasts. Each block pushes its result onto the job's result list; the caller pops until every block has answered,
so no Celery result backend is needed. Every block is claimed with SET NX before it is computed, so a block is
computed once even when redelivered, and a caller that is itself a worker process can compute unclaimed blocks
while it waits (``help_locally``): waiting on subtasks can then never deadlock a busy pool.

Scaling out: workers on other machines only need the broker URL (and the code); blocks are independent, the
matrix is fetched once per worker process, and the reduce is a concatenation (see bench/README.md).

Threshold: the analysis job switches to blocks when the collection has at least
``SCALESCOPE_DISTRIBUTED_MIN_SHAPES`` shapes (default 5000) and a Redis broker is configured.
"""

from __future__ import annotations

import base64
import json
import os
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.config import Settings, get_settings
from service.errors import AnalysisError

DEFAULT_BLOCK_SIZE = 500  # queries per task: ~3 s of work at N = 10,000 for 33 variants, fine-grained enough
KEY_PREFIX = "scalescope:blocks:"
KEY_TTL_SECONDS = 3600

Variant = tuple[int, ...]  # scale indices zeroed (dims i and T + i); () is the full descriptor


def distributed_min_shapes(settings: Settings | None = None) -> int:
    """``SCALESCOPE_DISTRIBUTED_MIN_SHAPES`` (default 5000): collections at least this large go to blocks."""
    return (settings or get_settings()).distributed_min_shapes


def should_distribute(n_shapes: int, settings: Settings | None = None) -> bool:
    """True when the collection is large enough and a Redis broker can carry the blocks."""
    settings = settings or get_settings()
    broker = settings.broker_url or ""
    return n_shapes >= distributed_min_shapes(settings) and broker.startswith(("redis://", "rediss://"))


def saliency_variants(T: int) -> list[Variant]:
    """The saliency stage: the full descriptor, then scale i masked for i = 0..T-1 (1 + T variants)."""
    return [()] + [(i,) for i in range(T)]


def query_blocks(n: int, block_size: int = DEFAULT_BLOCK_SIZE) -> list[tuple[int, int]]:
    """[start, stop) query ranges covering 0..n-1 in order."""
    if not isinstance(block_size, (int, np.integer)) or block_size < 1:
        raise ValueError(f"block_size must be a positive integer, got {block_size!r}")
    return [(s, min(n, s + block_size)) for s in range(0, n, block_size)]


def masked(X: np.ndarray, scales: Sequence[int]) -> np.ndarray:
    """Copy of X (N, 2T) with dimensions i and T + i zeroed for every scale i in ``scales`` (no renormalisation)."""
    T = X.shape[1] // 2
    bad = [i for i in scales if not 0 <= i < T]
    if bad:
        raise ValueError(f"scale indices {bad} are outside 0..{T - 1}")
    Z = X.copy()
    idx = list(scales)
    Z[:, idx] = 0.0
    Z[:, [T + i for i in idx]] = 0.0
    return Z


def block_ap(X: np.ndarray, codes: np.ndarray, start: int, stop: int, variants: Sequence[Variant]) -> np.ndarray:
    """AP (V, stop - start) of queries start..stop-1 (gallery: everyone else) for each variant of X (N, 2T)."""
    n = X.shape[0]
    if not 0 <= start < stop <= n:
        raise ValueError(f"query block [{start}, {stop}) is outside 0..{n}")
    from service.retrieval import evaluate

    query = np.zeros(n, dtype=bool)
    query[start:stop] = True
    out = np.empty((len(variants), stop - start))
    for v, scales in enumerate(variants):
        out[v] = evaluate(masked(X, scales) if scales else X, codes, query_mask=query).ap[start:stop]
    return out


@dataclass
class BlockRetrieval:
    """Per-query AP (V, N) (NaN: query without a relevant shape) and mAP (V,) of each variant."""

    variants: list[Variant]
    ap: np.ndarray
    mAP: np.ndarray
    n_blocks: int
    seconds: float
    computed_by: dict[str, int]  # who computed how many blocks ("caller", or a worker hostname:pid)

    @property
    def saliency(self) -> np.ndarray:
        """mAP_full - mAP_mask_i for saliency variants (variant 0 must be the full descriptor)."""
        if self.variants[0] != ():
            raise ValueError("saliency needs the full descriptor as variant 0")
        return self.mAP[0] - self.mAP[1:]


def reduce_blocks(parts: Sequence[tuple[int, int, np.ndarray]], n: int, n_variants: int) -> tuple[np.ndarray, np.ndarray]:
    """Blocks (start, stop, AP (V, B)) -> (AP (V, N), mAP (V,)); every query must be covered exactly once."""
    ap = np.full((n_variants, n), np.nan)
    covered = np.zeros(n, dtype=np.int64)
    for start, stop, block in parts:
        if block.shape != (n_variants, stop - start):
            raise AnalysisError(f"block [{start}, {stop}) returned shape {block.shape}")
        ap[:, start:stop] = block
        covered[start:stop] += 1
    if np.any(covered != 1):
        raise AnalysisError(f"{int(np.sum(covered != 1))} queries were covered {set(covered.tolist())} times")
    scored = np.isfinite(ap[0])
    mAP = ap[:, scored].mean(axis=1) if scored.any() else np.full(n_variants, np.nan)
    return ap, mAP


def evaluate_in_process(X: np.ndarray, labels, variants: Sequence[Variant], *,
                        block_size: int = DEFAULT_BLOCK_SIZE) -> BlockRetrieval:
    """The same blocks and reduce in this process (reference for the distributed run; small collections)."""
    from service.retrieval import label_codes

    X = _matrix(X)
    codes = label_codes(labels)[0]
    started = time.perf_counter()
    blocks = query_blocks(X.shape[0], block_size)
    parts = [(s, e, block_ap(X, codes, s, e, variants)) for s, e in blocks]
    ap, mAP = reduce_blocks(parts, X.shape[0], len(variants))
    return BlockRetrieval(list(variants), ap, mAP, len(blocks), time.perf_counter() - started,
                          {"caller": len(blocks)})


# ------------------------------------------------------------------------------------------------ Celery path


def _matrix(X) -> np.ndarray:
    A = np.ascontiguousarray(X, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] < 2 or A.shape[1] % 2:
        raise AnalysisError(f"descriptors must be an (N, 2T) matrix with N >= 2, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise AnalysisError("descriptors contain NaN or infinite values")
    return A


def _redis(settings: Settings):
    import redis

    if not (settings.broker_url or "").startswith(("redis://", "rediss://")):
        raise AnalysisError(f"distributed blocks need a Redis broker, CELERY_BROKER_URL is {settings.broker_url!r}")
    # The read timeout must exceed the BLPOP wait below (redis-py's default would cut a blocking pop short).
    return redis.Redis.from_url(settings.broker_url, socket_timeout=60, socket_connect_timeout=10)


def _encode(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.float64).tobytes()).decode()


_JOB_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # job -> (X, codes) in this worker process


def _job_data(client, job: str) -> tuple[np.ndarray, np.ndarray]:
    if job not in _JOB_CACHE:
        raw_x, raw_c, shape = client.mget(f"{KEY_PREFIX}{job}:X", f"{KEY_PREFIX}{job}:codes",
                                          f"{KEY_PREFIX}{job}:shape")
        if raw_x is None or raw_c is None or shape is None:
            raise AnalysisError(f"block job {job}: its descriptors expired or were never written")
        n, d = json.loads(shape)
        _JOB_CACHE.clear()  # one job at a time per process: never accumulate matrices
        _JOB_CACHE[job] = (np.frombuffer(raw_x, dtype=np.float64).reshape(n, d),
                           np.frombuffer(raw_c, dtype=np.int64))
    return _JOB_CACHE[job]


def _claim_and_compute(client, job: str, start: int, stop: int, variants: Sequence[Variant], who: str) -> bool:
    """Compute block [start, stop) unless someone claimed it first; push its result (or its error)."""
    if not client.set(f"{KEY_PREFIX}{job}:claim:{start}", who, nx=True, ex=KEY_TTL_SECONDS):
        return False
    try:
        X, codes = _job_data(client, job)
        ap = block_ap(X, codes, start, stop, [tuple(v) for v in variants])
        message = {"start": start, "stop": stop, "ap": _encode(ap), "by": who}
    except Exception as exc:  # the caller must learn about it now, not at its timeout
        message = {"start": start, "stop": stop, "error": f"{type(exc).__name__}: {exc}", "by": who}
    client.rpush(f"{KEY_PREFIX}{job}:out", json.dumps(message))
    client.expire(f"{KEY_PREFIX}{job}:out", KEY_TTL_SECONDS)
    return True


def _register_task():
    from workers.celery_app import app

    @app.task(name="scalescope.ap_block", acks_late=True, ignore_result=True)
    def ap_block_task(job: str, start: int, stop: int, variants: list[list[int]]) -> str:
        client = _redis(get_settings())
        done = _claim_and_compute(client, job, start, stop, variants, f"{os.uname().nodename}:{os.getpid()}")
        return "done" if done else "already claimed"

    return ap_block_task


ap_block_task = _register_task()


def evaluate_distributed(X: np.ndarray, labels, variants: Sequence[Variant], *, settings: Settings | None = None,
                         block_size: int = DEFAULT_BLOCK_SIZE, timeout: float = 3600.0,
                         help_locally: bool = True) -> BlockRetrieval:
    """Per-query AP of every variant over a Celery group of query blocks, reduced here.

    ``help_locally``: this process also computes unclaimed blocks while it waits (what the analysis job does, so
    that it never waits idle, nor forever on a pool it occupies itself). Raises :class:`AnalysisError` when a
    block failed and ``TimeoutError`` when blocks are missing after ``timeout`` seconds.
    """
    from celery import group

    from service.retrieval import label_codes

    settings = settings or get_settings()
    X = _matrix(X)
    codes = np.ascontiguousarray(label_codes(labels)[0], dtype=np.int64)
    if codes.shape[0] != X.shape[0]:
        raise AnalysisError(f"{X.shape[0]} descriptors but {codes.shape[0]} labels")
    variants = [tuple(int(i) for i in v) for v in variants]
    client = _redis(settings)
    job = uuid.uuid4().hex
    keys = [f"{KEY_PREFIX}{job}:{part}" for part in ("X", "codes", "shape")]
    started = time.perf_counter()
    pipe = client.pipeline()
    pipe.set(keys[0], X.tobytes(), ex=KEY_TTL_SECONDS)
    pipe.set(keys[1], codes.tobytes(), ex=KEY_TTL_SECONDS)
    pipe.set(keys[2], json.dumps(list(X.shape)), ex=KEY_TTL_SECONDS)
    pipe.execute()
    blocks = query_blocks(X.shape[0], block_size)
    try:
        group(ap_block_task.s(job, s, e, [list(v) for v in variants]) for s, e in blocks).apply_async()
        if help_locally:
            for s, e in blocks:
                _claim_and_compute(client, job, s, e, variants, "caller")
        parts, by = [], {}
        deadline = time.monotonic() + timeout
        while len(parts) < len(blocks):
            left = deadline - time.monotonic()
            item = client.blpop(f"{KEY_PREFIX}{job}:out", timeout=max(1, min(int(left), 5)))
            if item is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{len(blocks) - len(parts)} of {len(blocks)} query blocks missing after "
                                       f"{timeout} s (are workers running on the queue?)")
                continue
            message = json.loads(item[1])
            if "error" in message:
                raise AnalysisError(f"query block [{message['start']}, {message['stop']}) failed on "
                                    f"{message['by']}: {message['error']}")
            block = np.frombuffer(base64.b64decode(message["ap"]), dtype=np.float64)
            parts.append((message["start"], message["stop"], block.reshape(len(variants), -1)))
            by[message["by"]] = by.get(message["by"], 0) + 1
    finally:
        client.delete(*keys, f"{KEY_PREFIX}{job}:out", *[f"{KEY_PREFIX}{job}:claim:{s}" for s, _ in blocks])
    ap, mAP = reduce_blocks(parts, X.shape[0], len(variants))
    return BlockRetrieval(variants, ap, mAP, len(blocks), time.perf_counter() - started, by)


def large_collection_results(collection, *, K: int = 100, T: int = 32, hks_c: str = "4pi2", seed: int = 0,
                             n_random: int = 50, settings: Settings | None = None, progress=None) -> dict:
    """What the analysis job stores for a collection too large for the (T, N, N) suite: retrieval (mAP) and the
    ablation saliency of HKS and WKS, from query blocks on the workers (the caller helps). ``seed`` and
    ``n_random`` are accepted for the job's uniform call and unused (no random control at this size)."""
    report = progress or (lambda stage, fraction: None)
    doc: dict = {"retrieval": {}, "saliency": {}, "n_shapes": len(collection),
                 "n_classes": int(collection.classes.size), "timings": {}, "notes": []}
    for step, kind in enumerate(("HKS", "WKS")):
        X = collection.get(kind, K, T, hks_c)
        result = evaluate_distributed(X, collection.labels, saliency_variants(X.shape[1] // 2), settings=settings)
        doc["retrieval"][kind] = {"mAP": float(result.mAP[0])}
        doc["saliency"][kind] = [float(s) for s in result.saliency]
        doc["timings"][f"blocks_{kind}"] = result.seconds
        report("saliency", 0.5 * (step + 1))
    doc["notes"].append(f"{len(collection)} shapes: retrieval and saliency only, computed in query blocks on the "
                        f"workers (SCALESCOPE_DISTRIBUTED_MIN_SHAPES = {distributed_min_shapes(settings)}); the other "
                        "statistics need the (T, N, N) terms and were skipped")
    return doc
