"""Worked example of README "Audit your own descriptors": export a descriptor matrix from your own code as .npz.

The descriptor here stands for anything you compute yourself: the D2 shape distribution (Osada et al. 2002), a
histogram of distances between random surface points, divided by their mean distance (so it ignores scale), in
16 distance bins. Bin b is scale b: short-range bins 0-4, mid-range 5-10, long-range 11-15. It uses only NumPy
and trimesh, no ScaleScope code, as your own exporter would.

    python docs/examples/export_descriptors.py DATASET_DIR OUT.npz [--bins 16] [--pairs 20000] [--seed 0]

DATASET_DIR is a folder with a labels.csv (``file,class``), e.g. from ``scalescope dataset synthetic``. The
``names`` written are the labels.csv paths, which is how ``scalescope ingest`` names the meshes it stores, so an
import into the same dataset attaches each row to its stored mesh.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import trimesh


def d2_histogram(mesh: trimesh.Trimesh, bins: int, pairs: int, rng: np.random.Generator) -> np.ndarray:
    """(bins,) fraction of random point pairs per distance bin, distances divided by their mean, range [0, 3)."""
    points, _ = trimesh.sample.sample_surface(mesh, 2 * pairs, seed=int(rng.integers(2**31)))
    distances = np.linalg.norm(points[:pairs] - points[pairs:], axis=1)
    histogram, _ = np.histogram(distances / distances.mean(), bins=bins, range=(0.0, 3.0))
    return histogram / pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--bins", type=int, default=16)
    parser.add_argument("--pairs", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with open(args.dataset_dir / "labels.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    rng = np.random.default_rng(args.seed)
    X = np.stack([d2_histogram(trimesh.load(args.dataset_dir / row["file"], force="mesh"), args.bins, args.pairs,
                               rng) for row in rows])
    np.savez(args.out,
             names=np.array([row["file"] for row in rows]),  # (N,) unique strings
             labels=np.array([row["class"] for row in rows]),  # (N,) strings, '' = unlabelled
             X=X.astype(np.float32),  # (N, D) float32 or float64, finite
             scales=np.arange(args.bins))  # (D,) the scale of each dimension: here bin b is scale b
    print(f"wrote {args.out}: {X.shape[0]} shapes x {X.shape[1]} dims, {args.bins} scales")


if __name__ == "__main__":
    main()
