"""What the benchmarks write beside their numbers: the machine they ran on, and ``bench/results/<name>.json``."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def machine(**extra: Any) -> dict[str, Any]:
    """Platform, processor, CPU count and the BLAS thread setting (timings depend on all four), then ``extra``."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"), **extra}


def write_result(name: str, doc: dict[str, Any]) -> Path:
    """``doc`` as indented JSON in ``bench/results/<name>.json``; prints and returns the path."""
    path = RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2))
    print(f"wrote {path}")
    return path
