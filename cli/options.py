"""Options shared by the local and the remote commands, declared once so that they mean the same thing in both:
``analyze`` and ``remote analyze`` take the same analysis options with the same defaults
(:data:`service.analysis.request.DEFAULTS`, the API's too)."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import click

from service.laplacian_names import LAPLACIANS  # light: upload and remote load no NumPy/SciPy to declare it

# -h beside --help on every command (the group passes it down to every subcommand)
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}


def __getattr__(name: str) -> Any:
    """``HKS_CONSTANTS`` and ``n_boot_option`` are built on first use, from the analysis core (SciPy): importing
    this module stays light for the commands that do not analyse."""
    if name == "HKS_CONSTANTS":
        from service.descriptors import HKS_CONSTANTS

        return tuple(HKS_CONSTANTS)
    if name == "n_boot_option":
        return _n_boot_option()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_n_boot(ctx, param, value: int) -> int:
    from service.analysis.request import MIN_N_BOOT

    if value != 0 and value < MIN_N_BOOT:
        raise click.BadParameter(f"must be 0 (no intervals) or at least {MIN_N_BOOT}")
    return value


def _check_budget(ctx, param, value: float | None) -> float | None:
    if value is not None and value <= 0:
        raise click.BadParameter("must be a positive number of units")
    return value


@cache
def _n_boot_option() -> Callable:
    from service.analysis.request import DEFAULTS

    return click.option(
        "--n-boot", "n_boot", type=int, default=DEFAULTS.n_boot, show_default=True, callback=_check_n_boot,
        help="Bootstrap resamples for the intervals and three-way claim verdicts (seeded from --seed; 0: none).")


def hks_option(f: Callable) -> Callable:
    from service.analysis.request import DEFAULTS
    from service.descriptors import HKS_CONSTANTS

    return click.option("--hks-c", "hks_c", type=click.Choice(tuple(HKS_CONSTANTS)), default=DEFAULTS.hks_c,
                        show_default=True,
                        help="HKS time-range constant: the paper's 4 pi^2 or Sun et al.'s 4 ln 10.")(f)


REPAIR_HELP = ("Repair each mesh before its spectrum (the stored file stays as it is); --no-repair: the paper's "
               "path. Default: the dataset's default.")


def repair_options(f: Callable, *, repair_help: str = REPAIR_HELP) -> Callable:
    """``--repair/--no-repair``, ``--weld-tolerance``, ``--min-component-share``, ``--laplacian`` (``ingest``,
    ``compute``, ``reproduce``; ``upload`` sends them as form fields of every upload, with its own --repair help)."""
    options = [
        click.option("--repair/--no-repair", "repair", default=None, help=repair_help),
        click.option("--weld-tolerance", type=float, default=None,
                     help="With --repair: weld distance as a fraction of the bounding-box diagonal (default 1e-6)."),
        click.option("--min-component-share", type=float, default=None,
                     help="With --repair: drop components below this share of the area (default 0.01)."),
        click.option("--laplacian", type=click.Choice(LAPLACIANS), default=None,
                     help="cotan (the paper's) or robust (non-manifold meshes, point clouds). Default: the "
                          "dataset's."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


@cache
def _analysis_options() -> tuple[Callable, ...]:
    """Every option of an analysis, in ``--help`` order (defaults: :data:`service.analysis.request.DEFAULTS`)."""
    from service.analysis.request import DEFAULT_EXACT_BUDGET, DEFAULTS
    from service.descriptors import DEFAULT_DESCRIPTORS

    budget_text = f"{DEFAULT_EXACT_BUDGET:.0e}".replace("e+", "e")  # 2e10
    return (
        click.option("--descriptor", "descriptors", multiple=True, metavar="NAME",
                     help="Descriptor NAME to audit (repeatable): HKS, WKS, SIHKS, ShapeDNA, a full key "
                          f"(SIHKS/K100/T16) or an imported set. Default: {' and '.join(DEFAULT_DESCRIPTORS)}."),
        click.option("--primary", default=None, metavar="NAME",
                     help="The descriptor that gets fingerprints, overlap, robustness, interactions, Shapley "
                          "(default: WKS when listed, else the last --descriptor)."),
        click.option("--K", "K", type=int, default=None, help="Eigenpairs (default SCALESCOPE_K, the server's)."),
        click.option("--T", "T", type=int, default=None, help="Scales (default SCALESCOPE_T, the server's)."),
        hks_option,
        click.option("--seed", type=int, default=DEFAULTS.seed, show_default=True),
        click.option("--n-random", type=int, default=DEFAULTS.n_random, show_default=True,
                     help="Random weight vectors (Table 5)."),
        _n_boot_option(),
        click.option("--exact-budget", type=float, default=None, callback=_check_budget,
                     help="Query x gallery x variant units up to which interactions and Shapley are exact "
                          "(beyond: estimated on a seeded query sample, with standard errors). "
                          f"Default {budget_text}."),
        click.option("--use-finished", is_flag=True,
                     help="Analyse the finished meshes even if others still compute."),
        click.option("--laplacian", type=click.Choice(LAPLACIANS), default=None,
                     help=f"Analyse the descriptors of this Laplacian (default {DEFAULTS.laplacian}, the paper's)."),
        click.option("--quiet", is_flag=True, help="No progress bar."),
    )


def analysis_options(f: Callable) -> Callable:
    """Every option of an analysis (see :func:`_analysis_options`), in ``--help`` order."""
    for option in reversed(_analysis_options()):
        f = option(f)
    return f


def analysis_request(options: dict[str, Any]) -> dict[str, Any]:
    """The options of :func:`analysis_options` as keyword arguments of an analysis (service.usecases
    ``analyze_dataset`` and the API's ``AnalysisCreate``: the same names), ``quiet`` left out."""
    from service.descriptors import DEFAULT_DESCRIPTORS

    out = {k: v for k, v in options.items() if k != "quiet"}
    out["descriptors"] = list(out.get("descriptors") or []) or None
    if out.get("laplacian") is None:  # the default (cotan) is the callee's
        out.pop("laplacian", None)
    if out.get("primary") and not out["descriptors"]:
        out["descriptors"] = list(DEFAULT_DESCRIPTORS)
    return out
