"""Whole-job benchmark (issue 7, item 5): ``scalescope reproduce DATASET`` against bench/baseline_script.py
(the plain NumPy/SciPy researcher script doing the same work), both in this one run, same data, one BLAS thread.

ScaleScope runs as a user would run it: a fresh SQLite database in a temporary folder, the embedded local pool
with 2 worker processes (SCALESCOPE_WORKERS=2), default K_max = 150, every descriptor set, every statistic, the
report. The baseline uses a 2-process pool too. Wall seconds and CPU seconds (getrusage of the child process
tree) of both, the cores each used (CPU / wall) and the load average before each run; repetitions alternate
which one runs first (the machine is shared and its load drifts). Their HKS / WKS / HKS+WKS mAP must agree.
The stage profile of reproduce comes from its results.json timings and its database (per-mesh solver seconds;
descriptor seconds measured on 10 stored spectra).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/whole_job.py [DATASET_DIR] [--repeats 1] [--quick] [--out PATH]

Default dataset: faust-5k (100 meshes of ~5k vertices). ``--quick``: 30 SHREC'11 meshes (5 classes x 6).

Before the timed runs, numba's on-disk cache of the ranking kernel is made (a one-time cost per install, reported
as ``ranking_kernel_cache_untimed_s``), so that whichever program runs first does not pay it.

Install variants (issue 17), each repetition runs all of them: ``scalescope`` is the default install (``pip
install .``: scikit-sparse hidden by bench/no_cholmod, so the eigen stage uses QDLDL) and
``scalescope_fast`` the image's install (the fast extra: CHOLMOD), when scikit-sparse is installed here. The
ratios against the baseline of the same run are reported for both; ``goal_met`` is the default install's.
``scalescope_paper_sets``: the default install with ``SCALESCOPE_FAMILIES=off`` (the paper's HKS/WKS sets only, no
SI-HKS or ShapeDNA). ``spectrum_share_of_baseline_cpu``: the default install's eigen solves summed over the meshes
against the script's whole CPU time, the part of the ratio that the certified spectrum alone takes.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from descriptors import shared_root  # noqa: E402

from cli.bench import write_result  # noqa: E402

GOAL_RATIO = 0.35  # issue 17: the default install at <= 0.35 of the plain script (first round: 0.5)
NO_CHOLMOD = ROOT / "bench" / "no_cholmod"


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(args: list[str], env: dict) -> tuple[float, float]:
    """Wall and CPU seconds (the whole child process tree) of one command; raises on failure."""
    cpu, wall = children_cpu(), time.perf_counter()
    done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - wall, children_cpu() - cpu
    if done.returncode:
        raise SystemExit(f"{' '.join(args)} failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}")
    return wall, cpu


def subset(source: Path, dest: Path, n_classes: int, per_class: int) -> Path:
    """A labelled folder of symlinks to the first ``per_class`` meshes of the first ``n_classes`` classes."""
    with open(source / "labels.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    classes = sorted({r["class"] for r in rows})[:n_classes]
    (dest / "meshes").mkdir(parents=True)
    with open(dest / "labels.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["file", "class"])
        for c in classes:
            for r in [r for r in rows if r["class"] == c][:per_class]:
                name = Path(r["file"]).name
                (dest / "meshes" / name).symlink_to(source / r["file"])
                writer.writerow([f"meshes/{name}", c])
    return dest


def stage_profile(results: dict, db_url: str) -> dict:
    """Where reproduce's time went: pipeline timings, analysis stages, and eigen vs descriptors inside compute."""
    import numpy as np
    from sqlalchemy import func, select

    from service.config import Settings
    from service.descriptors import descriptor_sets
    from service.pipeline import descriptor_grid
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Spectrum

    timings = results.get("timings", {})
    settings = Settings(database_url=db_url)
    with session_scope(settings) as session:
        solver_sum, n_spectra = session.execute(select(func.sum(Spectrum.seconds), func.count(Spectrum.id))).one()
        ids = list(session.scalars(select(Spectrum.mesh_id).limit(10)))
        spectra = [repo.load_spectrum(session, i) for i in ids]
    start = time.perf_counter()
    for s in spectra:
        descriptor_sets(s, grid=descriptor_grid(100, 32))
    per_mesh_desc = (time.perf_counter() - start) / max(1, len(spectra))
    stages = {k: v for k, v in timings.items()
              if not k.endswith("seconds") and k != "meshes_computed" and isinstance(v, (int, float))}
    return {
        "ingest_s": timings.get("ingest_seconds"),
        "compute_s (eigen + descriptors + storage, 2 processes)": timings.get("compute_seconds"),
        "eigen_solver_s_sum_over_meshes": float(solver_sum or 0.0),
        "eigen_solver_s_mean_per_mesh": float(solver_sum or 0.0) / max(1, n_spectra),
        # solver wall summed over meshes / compute wall: how many pool processes were solving on average
        "pool_processes_solving": float(solver_sum or 0.0) / max(1e-9, timings.get("compute_seconds") or 0.0),
        "descriptors_s_per_mesh (18 sets, measured here on stored spectra)": per_mesh_desc,
        "analysis_wall_s (load + suite + report + store)": timings.get("analysis_wall_seconds"),
        "load_descriptors_s": timings.get("load_descriptors_seconds"),
        "run_analysis_s": timings.get("run_analysis_seconds"),
        "analysis_stages_s": {k: round(float(v), 4) for k, v in stages.items()},
        "report_s": timings.get("report_seconds"),
        "total_s": timings.get("total_seconds"),
        "unaccounted_s (start-up, imports, export)": None if timings.get("total_seconds") is None else float(
            timings["total_seconds"] - np.nansum([timings.get("ingest_seconds", 0), timings.get("compute_seconds", 0),
                                                  timings.get("analysis_wall_seconds", 0)])),
    }


def _dataset(args: argparse.Namespace, tmp: Path) -> Path:
    """DATASET_DIR, or the shared faust-5k (``--quick``: a 30-mesh SHREC'11 subset)."""
    if args.dataset_dir is None:
        root = shared_root()
        if root is None:
            sys.exit("shared/datasets not found: pass DATASET_DIR or set SCALESCOPE_SHARED")
        args.dataset_dir = (subset(root / "shrec11-simplified", tmp / "shrec30", 5, 6) if args.quick
                            else root / "faust-5k")
    return args.dataset_dir.resolve()


def _environment() -> dict:
    """One BLAS thread, the embedded local pool with 2 processes, this checkout on the path."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "SCALESCOPE_WORKERS": "2",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for var in ("CELERY_BROKER_URL", "CELERY_RESULT_BACKEND"):  # the embedded local pool, as a user would run it
        env.pop(var, None)
    return env


def _commands(rep: int, tmp: Path, dataset: Path, env: dict, db_url: str) -> dict[str, tuple[list[str], dict]]:
    """Each program's command line and environment for repetition ``rep`` (fresh databases and output folders)."""
    scalescope = str(Path(sys.executable).with_name("scalescope"))
    default_env = {**env, "DATABASE_URL": db_url,
                   "PYTHONPATH": str(NO_CHOLMOD) + os.pathsep + env["PYTHONPATH"]}  # QDLDL: pip install .
    return {
        "scalescope": ([scalescope, "reproduce", str(dataset), "--out", str(tmp / f"out{rep}"), "--quiet"],
                       default_env),
        "baseline": ([sys.executable, str(ROOT / "bench" / "baseline_script.py"), str(dataset),
                      "--out", str(tmp / f"baseline{rep}.json"), "--processes", "2"], env),
        "scalescope_fast": ([scalescope, "reproduce", str(dataset), "--out", str(tmp / f"fast{rep}"), "--quiet"],
                            {**env, "DATABASE_URL": f"sqlite:///{tmp / f'fast{rep}.db'}"}),
        "scalescope_paper_sets": (
            [scalescope, "reproduce", str(dataset), "--out", str(tmp / f"paper{rep}"), "--quiet"],
            {**default_env, "DATABASE_URL": f"sqlite:///{tmp / f'paper{rep}.db'}", "SCALESCOPE_FAMILIES": "off"}),
    }


def _outputs(tmp: Path, rep: int, programs: list[str]) -> tuple[dict, dict, dict, dict | None]:
    """(results, baseline, paper-sets results, fast results or None) of repetition ``rep``, each variant checked to
    have used its solver."""
    results = json.loads((tmp / f"out{rep}" / "results.json").read_text())
    baseline = json.loads((tmp / f"baseline{rep}.json").read_text())
    paper = json.loads((tmp / f"paper{rep}" / "results.json").read_text())
    solvers = set(results["config"]["solver"])
    if any("cholmod" in s for s in solvers):
        raise SystemExit(f"the default-install variant used CHOLMOD ({solvers}): bench/no_cholmod not effective")
    fast = None
    if "scalescope_fast" in programs:
        fast = json.loads((tmp / f"fast{rep}" / "results.json").read_text())
        sparse = any("lanczos" in s for s in solvers)  # small meshes (--quick) are solved densely by both
        if sparse and not any("cholmod" in s for s in fast["config"]["solver"]):
            raise SystemExit(f"the fast variant did not use CHOLMOD ({fast['config']['solver']})")
    return results, baseline, paper, fast


def _summary(dataset: Path, repeats: int, walls: dict, cpus: dict, runs: list[dict], outputs: tuple,
             warm: tuple[float, float]) -> tuple[dict, dict]:
    """(summary, retrieval figures) of the runs; ``outputs`` are the last repetition's (see :func:`_outputs`)."""
    results, baseline, paper, fast = outputs
    med = {k: statistics.median(v) for k, v in walls.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpus.items()}
    figures = {}
    for kind in ("HKS", "WKS", "HKS+WKS"):
        ours, theirs = results["retrieval"][kind]["mAP"], baseline["mAP"][kind]
        figures[kind] = {"scalescope_mAP": ours, "baseline_mAP": theirs, "abs_diff": abs(ours - theirs),
                         "paper_sets_abs_diff": abs(paper["retrieval"][kind]["mAP"] - ours)}
    ratio = med["scalescope"] / med["baseline"]
    has_fast = "scalescope_fast" in walls
    summary = {
        "dataset": str(dataset), "n_shapes": results.get("n_shapes"), "repeats": repeats,
        "median_wall_s": med, "median_cpu_s": med_cpu, "ratio_wall": ratio,
        "ratio_cpu": med_cpu["scalescope"] / med_cpu["baseline"], "goal_ratio": GOAL_RATIO,
        "median_cores_used": {k: statistics.median(r["cores_used"] for r in runs if r["program"] == k)
                              for k in walls},
        "goal_met": ratio <= GOAL_RATIO,
        "variants": {"scalescope": "default install (pip install .): QDLDL",
                     "scalescope_paper_sets": "default install, SCALESCOPE_FAMILIES=off (no SI-HKS / ShapeDNA)",
                     "scalescope_fast": "image / fast extra: CHOLMOD"},
        "ratio_wall_paper_sets": med["scalescope_paper_sets"] / med["baseline"],
        "ratio_cpu_paper_sets": med_cpu["scalescope_paper_sets"] / med_cpu["baseline"],
        "solvers": {"scalescope": results["config"]["solver"],
                    **({"scalescope_fast": fast["config"]["solver"]} if has_fast else {})},
        **({"ratio_wall_fast": med["scalescope_fast"] / med["baseline"],
            "ratio_cpu_fast": med_cpu["scalescope_fast"] / med_cpu["baseline"]} if has_fast else {}),
        "same_retrieval_figures": all(f["abs_diff"] < 1e-6 and f["paper_sets_abs_diff"] < 1e-12
                                      for f in figures.values()),
        "ranking_kernel_cache_untimed_s": {"wall": warm[0], "cpu": warm[1]},
    }
    return summary, figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", nargs="?", type=Path)
    parser.add_argument("--repeats", type=int, default=1, help="alternating repetitions of both (medians)")
    parser.add_argument("--quick", action="store_true", help="30 SHREC'11 meshes")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "whole_job.json"))
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="scalescope-bench-whole-"))
    dataset = _dataset(args, tmp)
    env = _environment()

    from service.spectrum import cholmod_available

    programs = ["scalescope", "baseline", "scalescope_paper_sets"] + (["scalescope_fast"] if cholmod_available()
                                                                      else [])
    walls = {name: [] for name in programs}
    cpus = {name: [] for name in programs}
    runs = []  # every run with the 1-minute load average before it: the machine is shared
    # numba compiles the ranking kernel into its on-disk cache once per install (the first analysis of a fresh
    # checkout pays it); made here, before any timed run, so that no repetition or variant pays it
    warm = run([sys.executable, "-c", "from service.retrieval import warm_up; warm_up()"], env)
    print(f"ranking kernel cache: {warm[0]:.1f} s wall, {warm[1]:.1f} s CPU (once, not timed)", flush=True)
    outputs = db_url = None
    for rep in range(args.repeats):
        db_url = f"sqlite:///{tmp / f'rep{rep}.db'}"  # fresh: nothing cached from an earlier repetition
        commands = _commands(rep, tmp, dataset, env, db_url)
        order = programs if rep % 2 == 0 else programs[::-1]  # alternate: load drifts
        for name in order:
            load = os.getloadavg()[0]
            w, c = run(*commands[name])
            walls[name].append(w)
            cpus[name].append(c)
            runs.append({"rep": rep, "program": name, "wall_s": w, "cpu_s": c, "cores_used": c / w,
                         "load_average_1m_before": round(load, 2)})
            print(f"rep {rep}: {name} {w:.1f} s wall, {c:.1f} s CPU ({c / w:.2f} cores, load {load:.2f} before)",
                  flush=True)
        outputs = _outputs(tmp, rep, programs)

    summary, figures = _summary(dataset, args.repeats, walls, cpus, runs, outputs, warm)
    profile = stage_profile(outputs[0], db_url)
    summary["spectrum_share_of_baseline_cpu"] = (profile["eigen_solver_s_sum_over_meshes"]
                                                 / summary["median_cpu_s"]["baseline"])
    doc = {"benchmark": "whole_job", "summary": summary, "retrieval": figures,
           "all_wall_s": walls, "all_cpu_s": cpus, "runs": runs,
           "stage_profile_scalescope": profile,
           "stage_profile_baseline": outputs[1]["timings"]}
    print(json.dumps(summary, indent=2))
    print(json.dumps(doc["stage_profile_scalescope"], indent=2))
    print(f"wrote {write_result(args.out, doc)}")


if __name__ == "__main__":
    main()
