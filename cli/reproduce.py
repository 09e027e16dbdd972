"""``scalescope reproduce DATASET_DIR --out DIR``: ingest, compute, analyse and report through the database.

Exactly the ingest / compute / analyze path of cli/db.py, on whatever DATABASE_URL and broker are
configured (default: a SQLite file and the local process pool). Re-running on the same data computes no mesh
twice: meshes are matched by sha256, spectra and descriptors already stored are reused; only the (cheap)
analysis runs again.
"""

from __future__ import annotations

import time

import click

from cli.db import echo_refusals, repair_choice, repair_options
from cli.options import hks_option, n_boot_option
from service.analysis.request import DEFAULTS, AnalysisRequest
from service.config import get_settings
from service.usecases import analyze_dataset, compute_dataset, export_analysis, ingest_dataset
from workers.dispatch import dispatcher


def register(group: click.Group) -> None:
    @group.command("reproduce")
    @click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
    @click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
                  help="Where results.json, report.md, report.html and figures/ go.")
    @click.option("--K", "K", type=int, default=DEFAULTS.K, show_default=True, help="Eigenpairs per descriptor.")
    @click.option("--T", "T", type=int, default=DEFAULTS.T, show_default=True, help="Scales per descriptor.")
    @hks_option
    @click.option("--dataset", help="Dataset name in the database (default: the folder's name).")
    @click.option("--seed", type=int, default=DEFAULTS.seed, show_default=True)
    @click.option("--n-random", type=int, default=DEFAULTS.n_random, show_default=True,
                  help="Random weight vectors (Table 5).")
    @n_boot_option
    @repair_options
    @click.option("--quiet", is_flag=True, help="No progress bars.")
    def reproduce(dataset_dir: str, out_dir: str, K: int, T: int, hks_c: str, dataset: str | None, seed: int,
                  n_random: int, n_boot: int, quiet: bool, repair, weld_tolerance, min_component_share,
                  laplacian) -> None:
        """Reproduce the paper's tables and figures on the labelled meshes of DATASET_DIR.

        Without --repair / --laplacian: the paper's path (no processing, the cotangent Laplacian), also for meshes
        stored earlier with other options. Meshes that cannot be computed are refused (each code with its remedy
        is printed) and the analysis runs on the rest."""
        settings = get_settings()
        work = dispatcher(settings)
        started = time.perf_counter()
        policy = repair_choice(repair, weld_tolerance, min_component_share)
        policy = None if policy is ... else policy  # reproduce states its options: default the paper's path
        laplacian = laplacian or DEFAULTS.laplacian
        request = AnalysisRequest(K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random, n_boot=n_boot,
                                  laplacian=laplacian)  # checked before anything is stored
        ingested = ingest_dataset(dataset_dir, dataset=dataset, settings=settings, repair=policy,
                                  laplacian=laplacian)
        click.echo(f"ingest: {len(ingested.added)} new mesh(es), {len(ingested.duplicates)} already stored "
                   f"in dataset {ingested.dataset!r}", err=True)
        computed = compute_dataset(work, ingested.dataset, K=K, T=T, hks_c=hks_c, settings=settings,
                                   progress=not quiet, repair=policy, laplacian=laplacian)
        refused = sum(n for n, _ in computed.dataset_failures.values())
        click.echo(f"compute: {computed.submitted} mesh(es) via {computed.broker} in {computed.seconds:.1f} s, "
                   f"{computed.failed} failed; {refused} mesh(es) of the dataset refused"
                   + (" (analysed without them):" if refused else ""), err=True)
        echo_refusals(computed.dataset_failures)
        t_analysis = time.perf_counter()
        analysis_id = analyze_dataset(work, ingested.dataset, request, settings=settings, progress=not quiet)
        timings = {
            "ingest_seconds": round(ingested.seconds, 3),
            "compute_seconds": round(computed.seconds, 3),
            "meshes_computed": computed.submitted,
            "analysis_wall_seconds": round(time.perf_counter() - t_analysis, 3),
            "total_seconds": round(time.perf_counter() - started, 3),
        }
        path = export_analysis(analysis_id, out_dir, settings=settings, extra_timings=timings)
        click.echo(f"analysis {analysis_id}: wrote {path}, report.md and report.html "
                   f"in {timings['total_seconds']:.1f} s")
