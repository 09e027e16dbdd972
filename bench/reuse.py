"""``compute`` of a dataset whose files are all stored already (with their spectra) in another dataset, against the
first computation, in one run: the second copies the spectra and descriptors (workers/tasks.py ``_reuse``) and
solves no eigenproblem.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/reuse.py ../shared/datasets/shrec11-simplified \
        [--workers 2] [--out bench/results/reuse.json]

A throwaway PostgreSQL database, the embedded local pool (no broker). Prints one JSON document: wall and CPU
seconds (this process and its pool children) of ingest and compute for both datasets, the ratio second/first and
how many of the second dataset's spectra carry the first one's solve (same solver, same seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed(function, *args, **kwargs):
    c0, w0 = cpu(), time.perf_counter()
    value = function(*args, **kwargs)
    return value, round(time.perf_counter() - w0, 3), round(cpu() - c0, 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from dataclasses import replace

    from bench.uploads import throwaway_database
    from service.config import get_settings
    from service.storage import repository as repo
    from service.storage.db import session_scope, upgrade
    from service.usecases import compute_dataset, ingest_dataset
    from workers.dispatch import dispatcher

    doc: dict = {"machine": f"{platform.machine()} {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
                 "dataset": str(args.dataset_dir), "workers": args.workers}
    with throwaway_database() as url:
        settings = replace(get_settings(), database_url=url, broker_url=None, workers=args.workers)
        upgrade(settings)
        work = dispatcher(settings)
        for name in ("first", "second"):
            ingested, iw, ic = timed(ingest_dataset, args.dataset_dir, dataset=name, settings=settings)
            computed, cw, cc = timed(compute_dataset, work, name, settings=settings, progress=False)
            doc[name] = {"meshes": len(ingested.added), "ingest_wall_s": iw, "ingest_cpu_s": ic,
                         "compute_wall_s": cw, "compute_cpu_s": cc, "computed": computed.submitted,
                         "failed": computed.failed}
        with session_scope(settings) as session:
            same = 0
            for mesh in repo.list_meshes(session, dataset_id=repo.require_dataset(session, "second").id,
                                         limit=None)[0]:
                source = repo.reusable_source(session, mesh, mesh.spectra[0].k_max, mesh.laplacian)
                a, b = mesh.spectra[0], session.get(type(mesh), source).spectra[0] if source else None
                same += bool(b is not None and (a.solver, a.seconds) == (b.solver, b.seconds))
        doc["second_spectra_copied"] = same
    doc["compute_wall_ratio_second_over_first"] = round(doc["second"]["compute_wall_s"] /
                                                        doc["first"]["compute_wall_s"], 3)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
