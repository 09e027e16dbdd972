"""ScaleScope as a library: numpy in, numpy out.

    import scalescope as ss
    V, F = ss.load_mesh("chair.off")                 # (n, 3) float64, (m, 3) int64
    sp = ss.spectrum(V, F, k=100)                    # sp.evals (k,), sp.evecs (n, k), sp.mass (n,)
    H = ss.hks(sp.evals, sp.evecs, T=32)             # (n, 32) per-vertex
    x = ss.global_descriptor(sp, "WKS", T=32)        # (64,) pooled, unit norm
    result = ss.audit({"HKS": X_hks, "mine": X_mine}, labels)   # X: (N, D) one row per shape
    result.claims; result.to_dict(); result.report("out/")
    client = ss.Client("http://host:8000", key)      # the REST API (datasets, uploads, analyses, results)

Every function is a thin face over the core (``service.*``): one code path per computation. Importing this
package loads no web, queue or database module (the names are resolved on first use).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from scalescope import _layout

_layout.install()

# public name -> module that defines it (imported on first access: `import scalescope` stays light)
_EXPORTS = {
    "load_mesh": "scalescope.numerics",
    "Spectrum": "scalescope.numerics",
    "spectrum": "scalescope.numerics",
    "hks": "scalescope.numerics",
    "wks": "scalescope.numerics",
    "sihks": "scalescope.numerics",
    "shapedna": "scalescope.numerics",
    "global_descriptor": "scalescope.numerics",
    "pool": "scalescope.numerics",
    "audit": "scalescope._audit",
    "AuditResult": "scalescope._audit",
    "Client": "scalescope.client",
    "ClientError": "scalescope.client",
}
__all__ = ["AuditResult", "Client", "ClientError", "Spectrum", "audit", "global_descriptor", "hks", "load_mesh",
           "pool", "shapedna", "sihks", "spectrum", "wks"]
assert sorted(__all__) == sorted(_EXPORTS)

if TYPE_CHECKING:  # for editors and type checkers; at run time __getattr__ imports on demand
    from scalescope._audit import AuditResult, audit
    from scalescope.client import Client, ClientError
    from scalescope.numerics import Spectrum, global_descriptor, hks, load_mesh, pool, shapedna, sihks, spectrum, wks


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'scalescope' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
