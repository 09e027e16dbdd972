"""The ranking passes: exact top k per query from the float32 pass or a projection filter, then the float64 rows.

:class:`RankingPasses` holds what the passes need of a process: the batch threads (a pool created after a fork),
each thread's scratch buffers, and the counters of which pass answered. Steps and bounds: :mod:`service.neighbors`.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from service.neighbors.bounds import (
    ABS_MARGIN,
    FLOAT32_SAFE_ABS,
    TINY_WEIGHT,
    U32,
    bounds32,
    exact_distances,
    kappa,
    near_bounds,
    upper_bound,
)
from service.neighbors.cache import Attached, projection_of
from service.neighbors.codes import CodedQuery, kernel, kth
from service.neighbors.heap import share_main_heap
from service.neighbors.matrix_file import H_DEAD, H_F32SAFE
from service.neighbors.projection import P_S, PROJ_SAMPLE_ROWS, Projection, projected_threshold, sample_rows

SAMPLE_STRIDE = 64  # tau0 from every 64th row: ~ the (64 k)-th distance, so step 2 keeps ~64 k rows
FUSED_BLOCK_ROWS = 8_192  # rows per block of the full pass: 2 MB at D = 64, still cached for the second product
# (measured at 1M x 64: 12 % faster than 16,384 rows, 4,096 no better, 1,024 20 % slower)
NORMS_BLOCK_ROWS = 65_536  # rows per block when the norms are known: one GEMV per block, ~1.05 x a whole GEMV
PROJ_PROBE = 256  # rows of smallest projected distance whose float32 bounds give tau0
PROJ_FULL_ELEMENTS = 1 << 20  # queries x rows up to which every g of a request is formed at once (4 MB)
PROJ_SAMPLE_GROUP = 16  # queries per product over the sample (16 x 65,536 float32 = 4 MB)
PROJ_BLOCK_ELEMENTS = 1 << 20  # queries x rows of projected values per GEMM block (4 MB of float32)
PROJ_MIN_LIMIT = 4096  # the filter gives up on a query when it would keep more than max(this, n / 8) rows
PROJ_SKIP_RATE = 0.5  # a weight vector whose recent queries fell back more often than this skips the filter ...
PROJ_RETRY_EVERY = 16  # ... except every 16th request, which tries it again (the data may have changed)
PROJ_SAMPLE_FIRST_RATE = 0.05  # from this fall-back rate a single query's sample product comes first (see below)
BATCH_SPLIT_QUERIES = 16  # a batch is divided over threads only into parts of at least this many queries
ROW_SPLIT_MIN_ROWS = 262_144  # an undivided request's full float32 pass is divided over threads from this many rows
CODED_MAX_QUERIES = 4  # up to this many queries the filter cannot narrow take the int8 code pass (one each); more
# share one float32 GEMM over the matrix instead (its cost grows slower with the queries than one pass each)
CODED_BLOCK_ROWS = 4096  # row ranges of the code pass are whole multiples of this
CODED_MIN_FALLBACK = 0.4  # ... for a weight vector whose filter fell back this often (two in a row): data the filter
# narrows (a rare query falls back) takes the full float32 pass as before, without mapping the codes' D bytes a row
# or loading numba in the process (~45 MB each); structureless data falls back every time and takes the codes


@dataclass
class _Filtered:
    """One request's state in the projection filter (:meth:`RankingPasses._projected_candidates`)."""

    PT: np.ndarray  # (m + 1, n) float32: the projected rows, coordinate-major
    X32: np.ndarray  # (n, D) float32 rows
    operand: np.ndarray  # (m + 1, B) float32: the GEMV operand of the queries
    qn: np.ndarray  # (B,) |p_q|^2
    delta: np.ndarray  # (B,)
    E: np.ndarray  # (B,)
    s: float  # the basis's spectral norm
    qw32: np.ndarray  # (B, D) float32 wd q
    wd: np.ndarray
    A: np.ndarray  # (B,)
    kk: int
    limit: int  # a query keeping more rows than this takes the full pass
    G: np.ndarray | None = None  # (B, n) every projected value at once, or None (row blocks)

    def thr(self, tau, j: int):
        """thr(tau) of query ``j`` (:func:`projected_threshold`)."""
        return projected_threshold(self.s, tau, self.delta[j], self.E[j], self.qn[j])

    def kth_upper(self, rows: np.ndarray, j: int) -> float:
        """The kk-th smallest float32 upper bound a + E of ``rows`` for query ``j``."""
        _, up = bounds32(self.X32[rows], self.qw32[j], self.wd, self.A[j])
        return np.partition(up, self.kk - 1)[self.kk - 1]


class RankingPasses:
    """Exact top-kk ranking over an attached index file (thread-safe; the base of :class:`NeighborIndex`)."""

    def __init__(self, projection_min_rows: int = 20_000, batch_threads: int = 1):
        self.projection_min_rows = projection_min_rows  # below it the full float32 pass is as cheap
        # a batch's queries are ranked in up to this many threads (the request's own and a pool): NumPy and BLAS
        # release the GIL, so the parts run on separate cores; each part scans the matrix itself
        self.batch_threads = max(1, int(batch_threads))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = 0
        self._lock = threading.Lock()  # the pool and the counters
        self._local = threading.local()  # per-thread scratch buffers
        self.projected = 0  # queries answered through a projection file
        self.full_passes = 0  # queries answered by the full float32 pass
        self.coded = 0  # queries answered by the pass over a projection's int8 row codes
        self.filter_skipped = 0  # requests of a reused weight vector that went straight to the full pass

    def _close_pool(self) -> None:
        """Stop this process's batch threads (outside any lock: a running part takes it to count)."""
        with self._lock:
            pool = self._pool if self._pool_pid == os.getpid() else None
            self._pool = None
        if pool is not None:
            pool.shutdown(wait=True)

    def _rank(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, kk: int, reuse: bool = False
              ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Exact top-kk live rows of [0, n) per query: (rows, float64 distances) lists, ranked.

        ``reuse``: the weight vector will be asked again (uniform, a saliency): scan its shared projection file
        (:class:`Projection`) instead of the whole float32 matrix; queries it cannot narrow take the full pass.
        A batch of at least 2 x BATCH_SPLIT_QUERIES queries is divided into up to ``batch_threads`` contiguous
        parts ranked at once (each query's answer is the same whichever part ranks it).
        """
        parts = min(self.batch_threads, Q.shape[0] // BATCH_SPLIT_QUERIES)
        if parts < 2:
            return self._rank_part(entry, n, Q, wd, kk, reuse, split_rows=True)
        chunks = np.array_split(np.arange(Q.shape[0]), parts)
        futures = [self._executor().submit(self._pooled, self._rank_part, entry, n, Q[c], wd, kk, reuse)
                   for c in chunks[1:]]
        try:
            results = [self._rank_part(entry, n, Q[chunks[0]], wd, kk, reuse)]
        finally:
            wait(futures)  # no part outlives the request (the matrix may be closed after it)
        results += [f.result() for f in futures]
        return [r for rows, _ in results for r in rows], [d for _, ds in results for d in ds]

    def _executor(self) -> ThreadPoolExecutor:
        """The batch threads of this process (created after a fork: a pool's threads do not survive one)."""
        with self._lock:
            if self._pool is None or self._pool_pid != os.getpid():
                share_main_heap()
                self._pool = ThreadPoolExecutor(self.batch_threads - 1, thread_name_prefix="neighbors-batch")
                self._pool_pid = os.getpid()
            return self._pool

    def _pooled(self, fn, *args):
        """``fn(*args)`` in a pool thread, which then drops its scratch buffers (see :meth:`search`)."""
        try:
            return fn(*args)
        finally:
            self._drop_scratch("g", "squares", "lows")

    def _rank_part(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, kk: int, reuse: bool,
                   split_rows: bool = False) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """:meth:`_rank` for queries Q (B, D) in the calling thread (``split_rows``: see :meth:`_candidates`)."""
        m = entry.matrix
        B = Q.shape[0]
        if kk == 0 or n == 0:
            return [np.empty(0, np.int64)] * B, [np.empty(0)] * B
        alive = m.alive[:n]
        with np.errstate(over="ignore"):  # only the float32 path uses A, and only for |q| < 1e18
            A = (np.square(Q) * wd).sum(axis=1)  # (B,) float64
        safe = (bool(m.header[H_F32SAFE]) and bool(np.all(np.abs(Q) < FLOAT32_SAFE_ABS))
                and not np.any((wd > 0) & (wd < TINY_WEIGHT)))  # wd as normalised by search
        if not safe:
            candidates = [np.flatnonzero(alive == 1)] * B
        else:
            candidates = self._float32_candidates(entry, n, Q, wd, A, kk, reuse, split_rows)
            candidates = [_narrow(m.X32, c, Q[j], wd, kk) for j, c in enumerate(candidates)]
        union = np.unique(np.concatenate(candidates)) if B > 1 else candidates[0]
        X64 = m.read_rows64(union)
        out_rows, out_d = [], []
        positions = m.positions[:n]
        for j in range(B):
            cand = candidates[j]
            sub = X64 if B == 1 else X64[np.searchsorted(union, cand)]
            d = exact_distances(Q[j:j + 1], sub, wd)[0] if cand.size else np.empty(0)
            order = np.lexsort((positions[cand], d))[:kk]
            out_rows.append(cand[order]), out_d.append(d[order])
        return out_rows, out_d

    def _float32_candidates(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, A: np.ndarray, kk: int,
                            reuse: bool, split_rows: bool) -> list[np.ndarray]:
        """Every query's candidate rows (a superset of its top kk and their ties) from the float32 rows: a reused
        weight vector's projection filter, then for the queries it cannot narrow (a single request's few, of a
        weight vector whose filter keeps falling back) the pass over the rows' int8 codes, and the full float32
        pass for what is left."""
        m = entry.matrix
        B = Q.shape[0]
        alive = m.alive[:n] if m.header[H_DEAD] else None
        candidates: list[np.ndarray | None] = [None] * B
        p = projection_of(entry, wd, n) if reuse and n >= self.projection_min_rows else None
        filtered = p is not None and self._worth_filtering(p)
        if filtered:
            candidates = self._projected_candidates(entry, p, n, Q, wd, A, kk, alive)
        rest = [j for j in range(B) if candidates[j] is None]
        if filtered:  # the weight vector's measured fall-back rate decides whether the next ones try it
            p.fallback_rate = 0.75 * p.fallback_rate + 0.25 * (len(rest) / B)
        coded = 0
        if p is not None and 0 < len(rest) <= CODED_MAX_QUERIES and p.fallback_rate >= CODED_MIN_FALLBACK:
            for j in rest:
                candidates[j] = self._coded_candidates(entry, p, n, Q[j], kk, split_rows)
            coded = len(rest)
            rest = [j for j in rest if candidates[j] is None]
            coded -= len(rest)
        with self._lock:  # batch parts count from several threads
            self.filter_skipped += p is not None and not filtered
            self.projected += B - len(rest) - coded
            self.coded += coded
            self.full_passes += len(rest)
        if rest:
            norms = self._norms(entry, p, wd, n) if p is not None else None
            full = self._candidates(entry, n, Q[rest], wd, A[rest], kk, alive, split_rows, norms)
            for j, c in zip(rest, full, strict=True):
                candidates[j] = c
        return candidates

    def _coded_candidates(self, entry: Attached, p: Projection, n: int, q: np.ndarray, kk: int, split_rows: bool
                          ) -> np.ndarray | None:
        """Candidate rows of query q (D,) from the pass over the projection's int8 row codes (steps and bounds:
        :mod:`service.neighbors.codes`), over ``batch_threads`` row ranges with ``split_rows``; None when a range
        would keep more than max(PROJ_MIN_LIMIT, n / 8) rows, or while the compiled passes are still loading (the
        full float32 pass answers)."""
        codes, info, alive = p.codes, p.cinfo, entry.matrix.alive
        if kernel() is None:  # still loading (this process's first use)
            return None
        cq = CodedQuery(p.mu, p.sw, p.scale, q)
        stride = SAMPLE_STRIDE if n >= SAMPLE_STRIDE * kk * 4 else 1
        srows = np.arange(0, n, stride)
        srows = srows[alive[srows] == 1]
        tau0 = kth(cq.bounds(codes, info, srows)[1], kk)
        limit = max(PROJ_MIN_LIMIT, n // 8)
        found = self._over_row_ranges(lambda a, b: cq.scan(codes, info, alive, tau0, a, b, limit), n,
                                      CODED_BLOCK_ROWS, split_rows)
        if any(f is None for f in found):
            return None
        rows = np.concatenate(found)
        if rows.size > kk:  # tau1: the kk-th smallest upper bound among them
            low, up = cq.bounds(codes, info, rows)
            rows = rows[low <= kth(up, kk)]
        return rows

    # ---- the projection filter of a reused weight vector
    @staticmethod
    def _worth_filtering(p: Projection) -> bool:
        """Try the projection filter for this request? Not when most of the weight vector's recent queries fell
        back to the full pass (structureless data: the filter's pass would only add to it), except every
        PROJ_RETRY_EVERY-th request, which measures it again."""
        p.asked += 1
        return p.fallback_rate <= PROJ_SKIP_RATE or p.asked % PROJ_RETRY_EVERY == 0

    def _norms(self, entry: Attached, p: Projection, wd: np.ndarray, n: int) -> np.ndarray:
        """(1 - kappa) B(x) of rows [0, n) for the projection's weight vector, float32 (n,), as :meth:`_scan`
        computes them; kept beside the projection (rows are append-only, so only new rows are computed)."""
        have = p.norms
        if have.shape[0] >= n:
            return have[:n]
        w32 = (wd * (1 - kappa(entry.matrix.D))).astype(np.float32)
        X32 = entry.matrix.X32
        out = np.empty(n, dtype=np.float32)
        out[:have.shape[0]] = have
        squares = np.empty((FUSED_BLOCK_ROWS, X32.shape[1]), dtype=np.float32)
        for s0 in range(have.shape[0], n, FUSED_BLOCK_ROWS):
            e = min(n, s0 + FUSED_BLOCK_ROWS)
            np.matmul(np.square(X32[s0:e], out=squares[:e - s0]), w32, out=out[s0:e])
        with entry.lock:
            if p.norms.shape[0] < n:
                p.norms = out
        return out

    def _projected_candidates(self, entry: Attached, p: Projection, n: int, Q: np.ndarray, wd: np.ndarray,
                              A: np.ndarray, kk: int, alive: np.ndarray | None) -> list[np.ndarray | None]:
        """Rows that may hold each query's top kk, from one pass over the projections (a GEMM over the batch);
        None: the filter would keep too many rows, that query takes the full pass.

        With g the projected values of the rows (:class:`Projection`), per query:
        1. on a sample of at most PROJ_SAMPLE_ROWS rows, the PROJ_PROBE * (sample / n) rows of smallest
           g; tau0 = the kk-th smallest of their float32 upper bounds a + E (any kk live rows' upper bounds bound
           the kk-th distance d_kk from above);
        2. one pass: rows with g <= thr(tau0), i.e. every row with d <= tau0;
           A query whose sample has more than n / 8 of its rows within thr(tau0) stops here (the full pass answers);
        3. tau1 = min(tau0, kk-th smallest upper bound of the 4 kk hits of smallest g); hits with g <= thr(tau1);
        4. their float32 bounds: tau2 = min(tau1, kk-th smallest upper bound), keep rows with a - E <= tau2.
        Every row with d <= d_kk (the top kk and every row tied with the kk-th) survives all four steps.
        """
        B = Q.shape[0]
        operand, qn, delta, E = p.query(Q)  # (m + 1, B) float32
        f = _Filtered(p.PT[:, :n], entry.matrix.X32[:n], operand, qn, delta, E, float(p.meta[P_S]),
                      (Q * wd).astype(np.float32), wd, A, kk, max(PROJ_MIN_LIMIT, n // 8))
        srows = sample_rows(n, PROJ_SAMPLE_ROWS)
        if alive is not None:
            srows = srows[alive[srows] == 1]
        # a few queries: their g for every row at once (the sample read from it); a large batch: the sample's
        # product first, then row blocks that stay in cache. A weight vector's first request and one that fell
        # back lately: the sample's product first too, so that a hopeless query reads 1/16 of the projections,
        # not all of them (structureless data would otherwise keep every page of the file resident for nothing)
        whole = B * n <= PROJ_FULL_ELEMENTS
        if whole and not (p.asked <= 1 or p.fallback_rate >= PROJ_SAMPLE_FIRST_RATE):
            self._whole_g(f, operand, B, n)
        tau0, hopeless = _filter_tau0(f, srows, n)
        if hopeless.all():
            return [None] * B
        if whole and f.G is None:
            self._whole_g(f, operand, B, n)
        r, c_, gv, counts = self._filter_pass(f, tau0, hopeless, alive, n)
        order = np.argsort(c_, kind="stable")  # by query, rows ascending within each (blocks in order)
        bounds = np.searchsorted(c_[order], np.arange(B + 1))
        out: list[np.ndarray | None] = []
        for j in range(B):
            if counts[j] > f.limit:
                out.append(None)
                continue
            idx = order[bounds[j]:bounds[j + 1]]
            out.append(_filter_refine(f, j, r[idx], gv[idx], tau0[j]))
        return out

    def _whole_g(self, f: _Filtered, operand: np.ndarray, B: int, n: int) -> None:
        """Every projected value g of the B queries at once, into ``f.G`` (B, n) (a scratch buffer)."""
        f.G = self._scratch("g", (B, n))
        if B == 1:  # a GEMV proper (BLAS takes the (1, m + 1) x (m + 1, n) product slower)
            np.matmul(operand[:, 0], f.PT, out=f.G[0])
        else:
            np.matmul(operand.T, f.PT, out=f.G)

    def _filter_pass(self, f: _Filtered, tau0: np.ndarray, hopeless: np.ndarray, alive: np.ndarray | None, n: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step 2 of :meth:`_projected_candidates`: (rows, query indices, g) of every hit g <= thr(tau0), by block
        then row, and each query's hit count (above ``f.limit``: the query stopped collecting)."""
        B = tau0.shape[0]
        thr = projected_threshold(f.s, tau0, f.delta, f.E, f.qn)[:, None]
        thr[hopeless] = -np.inf
        block = max(4096, PROJ_BLOCK_ELEMENTS // B)
        counts = np.where(hopeless, f.limit + 1, 0)
        found_r, found_c, found_g = [], [], []
        if f.G is not None:
            block = n
        else:
            buf = self._scratch("g", (B, min(block, n)))
        for s0 in range(0, n, block):
            e = min(n, s0 + block)
            g = f.G if f.G is not None else np.matmul(f.operand.T, f.PT[:, s0:e], out=buf[:, :e - s0])  # (B, bm)
            if alive is not None:
                g[:, alive[s0:e] == 0] = np.nan  # never <= any threshold
            hit = np.flatnonzero(g <= thr)  # flat (query, row) indices: one call for the block
            c_, r = np.divmod(hit, e - s0)
            found_r.append(r + s0), found_c.append(c_), found_g.append(g.ravel()[hit])
            counts += np.bincount(c_, minlength=B)
            thr[counts > f.limit] = -np.inf  # too many: stop collecting, the full pass answers it
        return np.concatenate(found_r), np.concatenate(found_c), np.concatenate(found_g), counts

    def _drop_scratch(self, *names: str) -> None:
        """Forget this thread's scratch buffers ``names`` (see :meth:`_scratch`)."""
        for name in names:
            self._local.__dict__.pop(name, None)

    def _scratch(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 buffer of ``shape`` reused by this thread's queries: a fresh multi-MB array page-faults on
        every use (a 4 MB GEMV output alone costs more than the GEMV). Single projected queries keep theirs;
        batches and full passes drop theirs afterwards (see :meth:`search`)."""
        size = int(np.prod(shape))
        have = getattr(self._local, name, None)
        if have is None or have.size < size:
            have = np.empty(size, dtype=np.float32)
            setattr(self._local, name, have)
        return have[:size].reshape(shape)

    def _candidates(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, A: np.ndarray, kk: int,
                    alive: np.ndarray | None, split_rows: bool = False, norms: np.ndarray | None = None
                    ) -> list[np.ndarray]:
        """Rows whose lower bound a - E is within the k-th upper bound (steps 1-2 of the package docstring): one
        pass over the float32 matrix, the weighted norms B(x) computed block by block in the same pass (a block
        is still in cache for its product), so a new weight vector costs no second pass and no stored norms.
        ``split_rows``: the pass over at least ROW_SPLIT_MIN_ROWS rows is divided into ``batch_threads``
        contiguous row ranges scanned at once (only from a request's own thread, never from a batch part).
        ``norms``: the rows' (1 - kappa) B(x) already known (:meth:`_norms`): the pass is then one GEMV (GEMM) per
        block and nothing else over the matrix."""
        m = entry.matrix
        kap = kappa(m.D)
        B = Q.shape[0]
        w32 = (wd * (1 - kap)).astype(np.float32)  # Blow = (1 - kappa) B(x) in float32
        Qw = (Q * wd).astype(np.float32)  # (B, D)
        X32 = m.X32[:n]
        if norms is not None and B == 1:
            return [self._one_known_norms(X32, n, Qw[0], float(A[0]), kk, alive, split_rows, norms[:n], kap)]
        up_scale = (1 + kap) / (1 - kap)
        # 1. tau0 from a strided sample (all rows when small)
        stride = SAMPLE_STRIDE if n >= SAMPLE_STRIDE * kk * 4 else 1
        srows = np.arange(0, n, stride)
        if alive is not None:
            srows = srows[alive[srows] == 1]
        # a strided view (BLAS reads it with a leading dimension; no 4 MB gather) unless dead rows are left out
        Xs = X32[0:n:stride] if alive is None else X32[srows]
        G = (Xs @ Qw.T).astype(np.float64)  # (s, B)
        Bs = np.square(Xs) @ w32 if norms is None else norms[srows]
        up = Bs[:, None].astype(np.float64) * up_scale + A[None, :] * (1 + kap) - 2.0 * G + ABS_MARGIN
        if srows.shape[0] >= kk:
            tau0 = np.partition(up, kk - 1, axis=0)[kk - 1]
        else:
            tau0 = np.full(B, np.inf)
        # 2. one pass: rows with a - E <= tau0 (in float32: threshold rounded up, kappa covers the rest)
        thr = np.nextafter((tau0 - A * (1 - kap) + ABS_MARGIN).astype(np.float32), np.float32(np.inf))
        # lows: <= 4 MB; with known norms no block is read twice, so larger blocks (fewer NumPy calls per row)
        block = min(FUSED_BLOCK_ROWS if norms is None else NORMS_BLOCK_ROWS,
                    max(1024, PROJ_BLOCK_ELEMENTS // max(B, 1)))
        found = self._over_row_ranges(lambda a, b: self._scan(X32, a, b, block, w32, Qw, thr, alive, norms), n,
                                      block, split_rows)  # in row order: each query's rows stay ascending
        r, c, low, b = (np.concatenate(x) for x in zip(*found, strict=True))
        low = low.astype(np.float64) + A[c] * (1 - kap) - ABS_MARGIN  # a - E per candidate
        # tau1: the k-th smallest upper bound among each query's candidates; keep those with a - E <= tau1
        upper = upper_bound(low, A[c], b, kap)
        out = []
        order = np.argsort(c, kind="stable")
        bounds = np.searchsorted(c[order], np.arange(B + 1))
        for j in range(B):
            idx = order[bounds[j]:bounds[j + 1]]
            out.append(np.sort(r[idx[_within_tau1(low[idx], upper[idx], kk)]]))
        return out

    def _one_known_norms(self, X32: np.ndarray, n: int, qw: np.ndarray, A: float, kk: int, alive: np.ndarray | None,
                         split_rows: bool, norms: np.ndarray, kap: float) -> np.ndarray:
        """:meth:`_candidates` of one query whose rows' norms are known: a - E - A (1 - kappa) of every row in one
        float32 buffer (n,) (one GEMV per block, over ``batch_threads`` row ranges), tau0 from every
        SAMPLE_STRIDE-th entry of that buffer (no second read of the matrix for the sample), then one threshold."""
        low = self._scratch("lows", (n,))
        qm2 = qw * np.float32(-2.0)  # exact (a power of two)

        def rows(a: int, b: int) -> None:
            for s in range(a, b, NORMS_BLOCK_ROWS):
                e = min(b, s + NORMS_BLOCK_ROWS)
                np.add(np.matmul(X32[s:e], qm2, out=low[s:e]), norms[s:e], out=low[s:e])

        self._over_row_ranges(rows, n, NORMS_BLOCK_ROWS, split_rows)
        if alive is not None:
            low[alive[:n] == 0] = np.nan  # never <= any threshold
        # 1. tau0: the kk-th smallest upper bound a + E among every SAMPLE_STRIDE-th live row
        stride = SAMPLE_STRIDE if n >= SAMPLE_STRIDE * kk * 4 else 1
        ls, bs = low[::stride], norms[::stride]
        ok = ~np.isnan(ls)
        ls64 = ls[ok].astype(np.float64) + A * (1 - kap) - ABS_MARGIN
        up = upper_bound(ls64, A, bs[ok], kap)
        tau0 = np.partition(up, kk - 1)[kk - 1] if up.size >= kk else np.inf
        # 2. rows with a - E <= tau0, then tau1 = the kk-th smallest upper bound among them (as _candidates)
        thr = np.nextafter(np.float32(tau0 - A * (1 - kap) + ABS_MARGIN), np.float32(np.inf))
        r = np.flatnonzero(low <= thr)
        lowc = low[r].astype(np.float64) + A * (1 - kap) - ABS_MARGIN
        return r[_within_tau1(lowc, upper_bound(lowc, A, norms[r], kap), kk)]

    def _over_row_ranges(self, fn, n: int, block: int, split_rows: bool) -> list:
        """``[fn(a, b)]`` over row ranges [a, b) of whole ``block``s covering [0, n), in row order: with
        ``split_rows`` and n >= ROW_SPLIT_MIN_ROWS, ``batch_threads`` ranges at once (the first in this thread, the
        others in the pool), else one range."""
        parts = self.batch_threads if split_rows and n >= ROW_SPLIT_MIN_ROWS else 1
        edges = [n * i // parts // block * block for i in range(parts)] + [n]
        scans = [self._executor().submit(self._pooled, fn, a, b) for a, b in zip(edges[1:-1], edges[2:], strict=True)]
        try:
            first = fn(0, edges[1])
        finally:
            wait(scans)
        return [first] + [f.result() for f in scans]

    def _scan(self, X32: np.ndarray, start: int, stop: int, block: int, w32: np.ndarray, Qw: np.ndarray,
              thr: np.ndarray, alive: np.ndarray | None, norms: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Step 2 of :meth:`_candidates` over rows [start, stop): (rows, query indices, float32 a - E - A (1 -
        kappa), float32 (1 - kappa) B(x)) of every (row, query) with a - E <= tau0, by row then query."""
        if norms is None:
            squares = self._scratch("squares", (block, X32.shape[1]))
        lows = self._scratch("lows", (block, Qw.shape[0]))
        Qm2 = Qw.T * np.float32(-2.0)  # exact (a power of two): fl(x . -2q) = -2 fl(x . q)
        if Qm2.shape[1] == 1:
            Qm2 = Qm2[:, 0]  # a GEMV proper for one query
            mask = np.empty(block, dtype=bool)
        found_r, found_c, found_low, found_b = [], [], [], []
        for s in range(start, stop, block):
            e = min(stop, s + block)
            Xb = X32[s:e]
            Bb = np.square(Xb, out=squares[:e - s]) @ w32 if norms is None else norms[s:e]  # (bm,)
            low = lows[:e - s]
            if Qm2.ndim == 1:  # one query: 1-D operations throughout (2-D ones over (bm, 1) cost per element)
                low1 = np.matmul(Xb, Qm2, out=low[:, 0])
                np.add(low1, Bb, out=low1)
                if alive is not None:
                    low1[alive[s:e] == 0] = np.nan  # never <= any threshold, even an infinite one
                r = np.flatnonzero(np.less_equal(low1, thr[0], out=mask[:e - s]))
                c = np.zeros(r.shape[0], dtype=np.int64)
            else:
                np.matmul(Xb, Qm2, out=low)  # (bm, B)
                low += Bb[:, None]
                if alive is not None:
                    low[alive[s:e] == 0] = np.nan
                r, c = np.nonzero(low <= thr[None, :])
            if r.size:
                found_r.append(r + s), found_c.append(c), found_low.append(low[r, c]), found_b.append(Bb[r])
        if not found_r:
            return (np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.float32), np.empty(0, np.float32))
        return tuple(np.concatenate(x) for x in (found_r, found_c, found_low, found_b))


def _within_tau1(low: np.ndarray, upper: np.ndarray, kk: int) -> np.ndarray:
    """Mask (r,) of one query's candidates whose lower bound a - E is within tau1, the kk-th smallest of their
    upper bounds (float32 rounding of a - E covered by 4 u); all of them when there are at most kk."""
    if low.size <= kk:
        return np.ones(low.size, dtype=bool)
    return low <= np.partition(upper, kk - 1)[kk - 1] * (1 + 4 * U32)


def _narrow(X32: np.ndarray, rows: np.ndarray, q: np.ndarray, wd: np.ndarray, kk: int) -> np.ndarray:
    """The candidate ``rows`` of query q (D,) that can still be among its top kk, by :func:`near_bounds` of their
    float32 rows (every row with d <= d_kk is a candidate, so d_kk <= the kk-th smallest upper bound, and such a
    row's lower bound is <= d <= d_kk): fewer float64 rows to read where the float32 pass's a -+ E, which is
    relative to the norms, cannot separate them."""
    if rows.size <= kk:
        return rows
    low, up = near_bounds(X32[rows], q, wd)
    return rows[low <= np.partition(up, kk - 1)[kk - 1]]


def _filter_tau0(f: _Filtered, srows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of :meth:`RankingPasses._projected_candidates` on the sample rows ``srows``: (tau0 (B,), hopeless
    (B,) bool: the sample's share of rows within thr(tau0) predicts more hits than ``f.limit``)."""
    B = f.operand.shape[1]
    tau0 = np.full(B, np.inf)
    hopeless = np.zeros(B, dtype=bool)
    c = max(6 * f.kk, PROJ_PROBE * srows.size // n)
    if srows.size >= c:
        Ps = f.PT[:, srows] if f.G is None else None  # (m + 1, s)
        for j in range(B):
            if f.G is not None:
                gs = f.G[j, srows]
            else:
                if j % PROJ_SAMPLE_GROUP == 0:
                    Gs = f.operand[:, j:j + PROJ_SAMPLE_GROUP].T @ Ps  # (<= group, s)
                gs = Gs[j % PROJ_SAMPLE_GROUP]
            t = np.partition(gs, c - 1)[c - 1] if c < srows.size else np.inf
            tau0[j] = f.kth_upper(srows[gs <= t], j)
            # the sample's share of rows within thr(tau0) predicts the pass's hits: too many, stop here
            share = np.count_nonzero(gs <= f.thr(tau0[j], j)) / gs.size
            hopeless[j] = share * n > f.limit
    return tau0, hopeless


def _filter_refine(f: _Filtered, j: int, rows: np.ndarray, gj: np.ndarray, tau: float) -> np.ndarray:
    """Steps 3-4 of :meth:`RankingPasses._projected_candidates` for query ``j``: its hits ``rows`` (ascending) with
    their g ``gj``, narrowed by tighter taus (fewer float32 rows to read)."""
    kk = f.kk
    if rows.size > 8 * kk:  # a tighter tau from the hits' best rows by g: fewer float32 rows to read
        best = np.argpartition(gj, 4 * kk - 1)[:4 * kk]
        tau = min(tau, f.kth_upper(rows[best], j))
        rows = rows[gj <= f.thr(tau, j)]
    if rows.size > kk:
        low, up = bounds32(f.X32[rows], f.qw32[j], f.wd, f.A[j])
        tau = min(tau, np.partition(up, kk - 1)[kk - 1])
        rows = rows[low <= tau * (1 + 4 * U32)]
    return rows
