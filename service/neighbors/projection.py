"""The lower-bound filter of a reused weight vector (uniform, ``saliency:<id>``): its shared projection file.

One file per (index file, weight vector) holds every row projected on the top PROJ_DIMS principal axes of the
weighted rows (:class:`Projection`); the projections' squared distance bounds d_w from below with a rigorous
float32 margin (:func:`projected_threshold`).
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np

from service.neighbors.bounds import ABS_MARGIN, U32, kappa
from service.neighbors.codes import code_scale, quantise
from service.neighbors.matrix_file import NeighborError, SharedMatrix

PROJ_MAGIC = 0x5353_4E50_0002  # "SSNP" + format 2 (format 1 had no row codes)
PROJ_DIMS = 16  # projected coordinates m: (m + 1) float32 per row, 68 MB per million rows
# (and the rows' int8 codes, D + 8 bytes per row: 72 MB per million rows at D = 64, read only where the filter
# gives up; see service.neighbors.codes)
PROJ_SAMPLE_ROWS = 65_536  # rows the principal axes are estimated from
# (p_h slots)
(P_MAGIC, P_D, P_M, P_CAP, P_N) = range(5)
(P_S, P_BUNC, P_BC) = range(3)


def _proj_layout(D: int, m: int, cap: int) -> dict[str, tuple[int, int]]:
    sections, offset = {}, 4096
    for name, nbytes in (("mu", 8 * D), ("sw", 8 * D), ("basis", 8 * m * D), ("P", 4 * cap * (m + 1)),
                         ("scale", 8 * D), ("codes", cap * D), ("cinfo", 8 * cap)):
        sections[name] = (offset, nbytes)
        offset = (offset + nbytes + 4095) // 4096 * 4096
    sections["end"] = (offset, 0)
    return sections


class Projection:
    """Rows projected on the top m principal axes of the w-weighted, centred rows, shared by the host's processes.

    With y(x) = sqrt(wd) (x - mu) and Pi the (m, D) basis (orthonormal rows up to round-off, spectral norm s),
    ||Pi (y(q) - y(x))||^2 <= s^2 d_w(q, x): the projections' squared distance bounds s^2 d_w from below and is
    scanned over m + 1 float32 per row instead of D. Row i holds p = fl32(Pi y(x32_i)) and fl32(|p|^2), stored
    coordinate-major ((m + 1, N)), so one GEMV with [-2 p_q, 1] gives g = |p|^2 - 2 p.p_q for every row.
    Rounding: x -> x32 moves Pi y by <= s u ||sqrt(wd) x||, p -> fl32 by <= u s ||y||, p_q by <= u s ||y(q)||,
    in all delta = 1.01 u s (sqrt(b_unc) + sqrt(b_c) + sqrt(A_c)), with b_unc, b_c the largest uncentred and
    centred weighted squared norms of the rows and A_c = ||y(q)||^2; the GEMV errs by <= kappa_{m+1} (|p_q|^2 +
    2 |p|^2). So a row with d_w <= tau has g <= thr(tau) := (s sqrt(tau) + delta)^2 + E - |p_q|^2, with
    E = 2 kappa_{m+1} s^2 (1 + 4u) (A_c + b_c). Rows appended later are projected on the same axes (still a
    bound; a rebuilt index file gets new axes).

    The file also holds every row's int8 codes in the same y coordinates (``codes`` (cap, D), ``cinfo`` (cap, 2):
    :mod:`service.neighbors.codes`), the full pass of the queries the projections cannot narrow.
    """

    def __init__(self, path: Path):
        self.path = path
        self.fd = os.open(path, os.O_RDWR)
        try:
            head = np.frombuffer(os.pread(self.fd, 64, 0), dtype="<i8")
            if head[P_MAGIC] != PROJ_MAGIC:
                raise NeighborError(f"{path} is not a ScaleScope projection file")
            self.D, self.m, self.cap = int(head[P_D]), int(head[P_M]), int(head[P_CAP])
            self.sections = _proj_layout(self.D, self.m, self.cap)
            self._mm = mmap.mmap(self.fd, self.sections["end"][0], mmap.MAP_SHARED,
                                 mmap.PROT_READ | mmap.PROT_WRITE)
        except BaseException:
            os.close(self.fd)
            raise
        buf = memoryview(self._mm)
        self.header = np.frombuffer(buf[:128], dtype="<i8")
        self.meta = np.frombuffer(buf[128:256], dtype="<f8")

        def view(name, dtype, shape):
            off, n = self.sections[name]
            return np.frombuffer(buf[off:off + n], dtype=dtype).reshape(shape)

        self.mu = view("mu", "<f8", (self.D,))
        self.sw = view("sw", "<f8", (self.D,))
        self.basis = view("basis", "<f8", (self.m, self.D))
        self.PT = view("P", "<f4", (self.m + 1, self.cap))  # coordinate-major: a GEMV streams m + 1 rows
        self.scale = view("scale", "<f8", (self.D,))
        self.codes = view("codes", np.int8, (self.cap, self.D))
        self.cinfo = view("cinfo", "<f4", (self.cap, 2))
        # process-local: the rows' (1 - kappa) B(x) for this weight vector (float32 (n,), 4 MB per million rows),
        # so a full pass is one GEMV per block; and the filter's recent fall-back rate (see RankingPasses._rank_part)
        self.norms = np.empty(0, dtype=np.float32)
        self.fallback_rate = 0.0
        self.asked = 0

    @property
    def n(self) -> int:
        return int(self.header[P_N])

    @property
    def nbytes(self) -> int:
        return self.sections["end"][0]

    def write(self, X32: np.ndarray, start: int) -> None:
        """Project rows [start, start + len(X32)) (the caller holds the file's lock, then publishes n)."""
        step = 1 << 15
        for s in range(0, X32.shape[0], step):
            X = X32[s:s + step].astype(np.float64)
            b_unc = float((np.square(X) @ np.square(self.sw)).max(initial=0.0))
            Y = (X - self.mu) * self.sw
            b_c = float(np.square(Y).sum(axis=1).max(initial=0.0))
            p = (Y @ self.basis.T).astype(np.float32)
            cols = slice(start + s, start + s + p.shape[0])
            self.PT[:self.m, cols] = p.T
            self.PT[self.m, cols] = np.square(p.astype(np.float64)).sum(axis=1)
            self.codes[cols], self.cinfo[cols] = quantise(X, Y, self.sw, self.scale)
            self.meta[P_BUNC] = max(self.meta[P_BUNC], b_unc * (1 + 8 * U32))
            self.meta[P_BC] = max(self.meta[P_BC], b_c * (1 + 8 * U32))

    def query(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For queries Q (B, D): the GEMV operand (m + 1, B) float32, |p_q|^2 (B,), delta (B,) and E (B,)."""
        Yq = (Q - self.mu) * self.sw
        Ac = np.square(Yq).sum(axis=1)
        pq = (Yq @ self.basis.T).astype(np.float32)  # (B, m)
        operand = np.empty((self.m + 1, Q.shape[0]), dtype=np.float32)
        operand[:self.m] = -2 * pq.T
        operand[self.m] = 1
        qn = np.square(pq.astype(np.float64)).sum(axis=1)
        s, b_unc, b_c = (float(x) for x in self.meta[[P_S, P_BUNC, P_BC]])
        delta = 1.01 * U32 * s * (np.sqrt(b_unc) + np.sqrt(b_c) + np.sqrt(Ac)) + ABS_MARGIN
        E = 2 * kappa(self.m + 1) * s * s * (1 + 4 * U32) * (Ac + b_c) + ABS_MARGIN
        return operand, qn, delta, E

    def close(self) -> None:
        """As :meth:`SharedMatrix.close`: an in-flight query may still hold this projection."""
        try:
            self._mm.close()
        except BufferError:
            pass

    def __del__(self) -> None:
        fd, self.fd = getattr(self, "fd", None), None
        if fd is not None:
            os.close(fd)


def sample_rows(n: int, size: int, run: int = 512) -> np.ndarray:
    """About ``size`` row indices of [0, n) in evenly spread runs of ``run`` consecutive rows (all rows when
    n <= size): a sample a coordinate-major scan reads run by run, not cache line by cache line."""
    if n <= size:
        return np.arange(n)
    starts = np.linspace(0, n - run, size // run).astype(np.int64)
    return (starts[:, None] + np.arange(run)).ravel()


def principal_axes(X32: np.ndarray, alive: np.ndarray, wd: np.ndarray, m: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(mu (D,), sqrt(wd) (D,), basis (m, D), Y (s, D)): the top m principal axes of the weighted live rows (a
    sample), and the sample's y coordinates (the codes' scale is taken from them)."""
    live = np.flatnonzero(alive)
    if live.size > PROJ_SAMPLE_ROWS:
        live = live[np.linspace(0, live.size - 1, PROJ_SAMPLE_ROWS).astype(np.int64)]
    X = X32[live].astype(np.float64)
    mu = X.mean(axis=0) if X.shape[0] else np.zeros(X32.shape[1])
    sw = np.sqrt(wd)
    Y = (X - mu) * sw
    _, vectors = np.linalg.eigh(Y.T @ Y)
    return mu, sw, np.ascontiguousarray(vectors[:, ::-1][:, :m].T), Y


def create_projection(path: Path, m: SharedMatrix, wd: np.ndarray, n: int) -> None:
    """Build the projection file of rows [0, n) of ``m`` for ``wd`` into a temporary file, then rename it."""
    dims = min(PROJ_DIMS, m.D)
    mu, sw, basis, Ys = principal_axes(m.X32[:n], m.alive[:n] == 1, wd, dims)
    sections = _proj_layout(m.D, dims, m.cap)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.truncate(sections["end"][0])
    try:
        head = np.zeros(8, dtype="<i8")
        head[[P_MAGIC, P_D, P_M, P_CAP]] = [PROJ_MAGIC, m.D, dims, m.cap]
        with open(tmp, "r+b") as f:
            f.write(head.tobytes())
        p = Projection(tmp)
        try:
            p.mu[:], p.sw[:], p.basis[:] = mu, sw, basis
            p.scale[:] = code_scale(Ys)
            p.meta[P_S] = float(np.linalg.norm(basis, 2)) * (1 + 1e-9)
            p.write(m.X32[:n], 0)
            p.header[P_N] = n
            p._mm.flush()
        finally:
            p.close()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------------------------
# per-process registry


def projected_threshold(s: float, tau, delta, E, qn):
    """thr(tau) of :class:`Projection` rounded up to float32: every row with d_w <= tau has g <= thr(tau)
    (scalars, or (B,) arrays for B queries)."""
    thr = (s * np.sqrt(np.asarray(tau) * (1 + 1e-12)) + delta) ** 2 + E - qn
    return np.nextafter(np.asarray(thr).astype(np.float32), np.float32(np.inf))

