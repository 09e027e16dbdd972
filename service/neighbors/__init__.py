"""Exact weighted k nearest shapes over one shared, memory-mapped descriptor matrix per (dataset, descriptor).

The distance is the paper's weighted distance with one weight per *dimension* ``wd`` (D,):
d_w(x, y) = sum_d wd_d (x_d - y_d)^2. For the built-in pooled descriptors wd = [w, w] (scale i owns dims i and T + i,
the paper's d_w); for an imported set wd = w[scales]. Ranking: ascending distance, ties by upload position.

How a query is answered exactly without a float64 pass over the whole matrix
-----------------------------------------------------------------------------
The index file holds every row twice: float32 (scanned; memory-mapped and shared by every process of the host)
and float64 (never mapped: only candidate rows are read with ``os.pread``, so they cost page cache, not process
memory). With A = sum wd q^2 (float64) and B(x) = sum wd x32^2 (float32, in the same pass), one BLAS
product G = X32 (wd q) gives the approximation a(x) = A + B(x) - 2 G(x) of d_w(q, x). Rounding x to float32
moves sqrt(d_w) by at most u ||x||_w (u = 2^-24, triangle inequality in the w-norm), and the float32 products and
sums of D terms err by at most gamma_D (A + B) (Cauchy-Schwarz bounds |sum wd q x| by (A + B) / 2); the float64
reference itself errs by (D + 3) 2^-53 (A + B). All of it is below E(x) = kappa (A + B(x)) with
kappa = (4 D + 32) u, so a(x) - E(x) <= d(x) <= a(x) + E(x) for every row. Then:

1. tau0 = the k-th smallest upper bound a + E over a strided sample of rows (any k rows' upper bounds bound the
   true k-th smallest distance d_k from above);
2. candidates = rows with a - E <= tau0, then tau1 = the k-th smallest upper bound among them, candidates with
   a - E <= tau1. Every row with d <= d_k (the true top k, and every row tied with the k-th) is a candidate,
   because a - E <= d <= d_k <= tau1;
3. candidates beyond k are first narrowed by bounds from their float32 rows whose width is relative to the
   distance, not to the norms (:func:`~service.neighbors.bounds.near_bounds`: rows far from the origin but close
   to the query, such as replicated shapes); the rest's float64 rows are read and ranked by
   :func:`exact_distances`, ties by position.

No fallback is ever needed for correctness (the bound always holds); when float32 cannot represent the data
(|x| > 1e18, where squares would overflow) the index scans the float64 rows instead (``float32_safe`` = 0).

Any weight scale: rankings do not change when all weights are multiplied by one number, so the index ranks with
the weights divided by a power of two that brings the largest into (2^-16, 1] (:func:`normalised_weights`) and
multiplies the distances back (exact: the same bits as in the original scale). E carries an absolute term
(ABS_MARGIN) for float32 products that underflow; a weight vector spanning more than 2^100 takes the float64 path.
A distance beyond float64's range (~1.8e308: values near 1e308, a query of 1e200) is +inf, ranked after every finite
one; an answer that would contain one is refused (``distance_out_of_range``, 422), never sent as Infinity.

Sharing and freshness
---------------------
One file per (database, dataset, descriptor key) under ``cache_dir``: the first process builds it under an
exclusive ``flock`` into a temporary file and renames it into place; the others map it. The file is sized with
spare capacity; when the dataset's version (``datasets.version``) moved on, the process that notices takes the
lock and appends the rows with a descriptor id above the file's watermark (a primary-key range scan: cost
proportional to the new rows). A replaced descriptor (a mesh recomputed, a set re-imported) appends its new row
and tombstones the old one. Deleted shapes are caught at answer time: the top rows of every answer are checked
against the database in the same query that fetches their names (one indexed look-up of k ids); a row that is
gone is tombstoned in the shared file and the query re-ranked, so a deleted shape never appears. A
reconciliation (``(count, sum of descriptor ids)`` in the database against the file's live rows, at most every
``reconcile_seconds`` after a change, after every change up to ``reconcile_rows`` rows) drops deleted rows from the
count of shapes compared and catches what an id watermark cannot see (a transaction that committed a lower id
after a higher one: its rows appear within ``reconcile_seconds``); a missed row triggers a rebuild. When the capacity is
exhausted, or a third of the rows are tombstones, the file is rebuilt and the old one marked superseded (every process
re-maps on its next query).

Reused weight vectors: a projection filter
------------------------------------------
Uniform weights and ``saliency:<id>`` are asked again and again; for them (``reuse``) a second shared file per
(index file, weight vector) holds every row projected on the top 16 principal axes of the weighted rows
(:class:`Projection`: 68 bytes per row, coordinate-major). The projections' squared distance bounds d_w from
below, with a rigorous float32 margin, so one GEMV (a GEMM for a batch) over 17 float32 per row instead of 64
finds every row that can be within the k-th distance; those rows' float32 bounds and float64 rows finish as
above. How much it prunes depends on the data: smooth, correlated descriptors (HKS/WKS) keep ~k rows;
structureless ones keep most rows. Such a query (one of a single request's few) then takes a pass over the rows'
int8 codes, held in the same file (:mod:`~service.neighbors.codes`: y = sqrt(wd) (x - mu) quantised per dimension,
each row with its own distance to its code, so L <= d <= U row by row; a compiled pass reads D bytes per row, a
quarter of the float32 matrix), and only what that cannot narrow to n / 8 rows (or a batch) takes the full float32
pass. The answer is exact either way.

Per process, attached matrices and their projection files are bounded in bytes (LRU).

Modules: :mod:`~service.neighbors.bounds` (the distance, its float32 bounds, the reference ranking),
:mod:`~service.neighbors.matrix_file` and :mod:`~service.neighbors.projection` (the two shared-file formats;
the projection's int8 row codes: :mod:`~service.neighbors.codes`, compiled in ``_code_kernel``),
:mod:`~service.neighbors.passes` (the ranking passes), :mod:`~service.neighbors.index` (the index: attach, build
(:mod:`~service.neighbors.build`), locks (:mod:`~service.neighbors.locks`), the LRU (:mod:`~service.neighbors.cache`),
reconciliation (:mod:`~service.neighbors.reconcile`), search), :mod:`~service.neighbors.heap` (glibc heap calls).
"""

from service.neighbors.bounds import (
    ABS_MARGIN,
    FLOAT32_SAFE_ABS,
    TINY_WEIGHT,
    U32,
    brute_force,
    dimension_weights,
    exact_distances,
    kappa,
    normalised_weights,
    pooled_scales,
)
from service.neighbors.cache import Attached
from service.neighbors.heap import share_main_heap, trim_heap
from service.neighbors.index import Answer, NeighborIndex, log
from service.neighbors.matrix_file import (
    H_CAP,
    H_CREATED,
    H_D,
    H_DEAD,
    H_DIRTY,
    H_F32SAFE,
    H_MAGIC,
    H_MAX_DESC,
    H_MAX_MESH,
    H_N,
    H_SUPERSEDED,
    H_VERSION,
    HEADER_BYTES,
    HEADER_INTS,
    MAGIC,
    NeighborError,
    SharedMatrix,
    create_file,
)
from service.neighbors.passes import (
    BATCH_SPLIT_QUERIES,
    FUSED_BLOCK_ROWS,
    NORMS_BLOCK_ROWS,
    PROJ_BLOCK_ELEMENTS,
    PROJ_FULL_ELEMENTS,
    PROJ_MIN_LIMIT,
    PROJ_PROBE,
    PROJ_RETRY_EVERY,
    PROJ_SAMPLE_GROUP,
    PROJ_SKIP_RATE,
    ROW_SPLIT_MIN_ROWS,
    SAMPLE_STRIDE,
)
from service.neighbors.projection import (
    P_BC,
    P_BUNC,
    P_CAP,
    P_D,
    P_M,
    P_MAGIC,
    P_N,
    P_S,
    PROJ_DIMS,
    PROJ_MAGIC,
    PROJ_SAMPLE_ROWS,
    Projection,
    create_projection,
    principal_axes,
    sample_rows,
)

__all__ = [
    "ABS_MARGIN", "Answer", "Attached", "BATCH_SPLIT_QUERIES", "brute_force", "create_file", "create_projection",
    "dimension_weights", "exact_distances", "FLOAT32_SAFE_ABS", "FUSED_BLOCK_ROWS", "H_CAP", "H_CREATED", "H_D",
    "H_DEAD", "H_DIRTY", "H_F32SAFE", "H_MAGIC", "H_MAX_DESC", "H_MAX_MESH", "H_N", "H_SUPERSEDED", "H_VERSION",
    "HEADER_BYTES", "HEADER_INTS", "kappa", "log", "MAGIC", "NeighborError", "NeighborIndex", "normalised_weights",
    "NORMS_BLOCK_ROWS", "P_BC", "P_BUNC", "P_CAP", "P_D", "P_M", "P_MAGIC", "P_N", "P_S", "pooled_scales",
    "principal_axes", "PROJ_BLOCK_ELEMENTS", "PROJ_DIMS", "PROJ_FULL_ELEMENTS", "PROJ_MAGIC", "PROJ_MIN_LIMIT",
    "PROJ_PROBE", "PROJ_RETRY_EVERY", "PROJ_SAMPLE_GROUP", "PROJ_SAMPLE_ROWS", "PROJ_SKIP_RATE", "Projection",
    "ROW_SPLIT_MIN_ROWS", "sample_rows", "SAMPLE_STRIDE", "share_main_heap", "SharedMatrix", "TINY_WEIGHT",
    "trim_heap", "U32",
]
