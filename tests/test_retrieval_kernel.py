"""The survivor-only ranking kernel against a full sort of every row (ties, exclusions, empty rows)."""

from __future__ import annotations

import numpy as np
import pytest

from service.retrieval import (
    PAD_KEY,
    pack_keys,
    rank_relevant,
    rank_rows,
    relevant_counts,
    relevant_index,
    sort_tags,
)


def _case(seed: int, n: int = 90, n_rows: int = 40):
    rng = np.random.default_rng(seed)
    codes = rng.integers(0, 7, size=n)
    codes[-1] = 7  # a single-member class: its query has no relevant item
    gallery = rng.random(n) < 0.8
    rows = np.sort(np.r_[rng.choice(n - 1, n_rows - 1, replace=False), n - 1])
    cols = np.flatnonzero(gallery)
    # Quantised distances: many exact ties, so the index tie rule is exercised; some negative residue.
    D = np.round(rng.random((rows.size, cols.size)) * 8) / 8 - (rng.random((rows.size, cols.size)) < 0.05) * 1e-18
    return codes, gallery, rows, cols, D


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_survivor_ranking_equals_the_full_sort(seed):
    codes, gallery, rows, cols, D = _case(seed)
    n = codes.size
    tags = sort_tags(codes, rows, gallery, cols)
    n_rel = relevant_counts(codes, rows, gallery)
    full = rank_rows(D, tags, n_rel, n)
    keys = pack_keys(D, tags, n)
    pos, valid = relevant_index(codes, rows, gallery, cols)
    assert np.array_equal(valid.sum(axis=1), n_rel)
    flat = pos + (np.arange(rows.size) * cols.size)[:, None]
    ap, p5, seen = np.full(rows.size, np.nan), np.full(rows.size, np.nan), []
    for group, ranking in rank_relevant(keys, flat, valid, n_rel):
        ap[group], p5[group] = ranking.average_precision(), ranking.precision_at(5)
        w = ranking.keys.shape[1]
        # Every row is the full ranking cut after its last relevant item, then padding.
        for g, row in zip(group, ranking.keys):
            cut = int(np.flatnonzero((full.keys[g] & 1) == 0).max()) + 1
            assert np.array_equal(row[:cut], full.keys[g, :cut]) and np.all(row[cut:] == PAD_KEY) and cut <= w
        seen += list(group)
    np.testing.assert_array_equal(ap, full.average_precision())  # bit-identical, NaN where no relevant item
    np.testing.assert_array_equal(p5, full.precision_at(5))
    assert sorted(seen) == list(np.flatnonzero(n_rel > 0)) and n_rel[-1] == 0


def test_single_group_is_one_truncated_ranking():
    codes, gallery, rows, cols, D = _case(5)
    tags = sort_tags(codes, rows, gallery, cols)
    n_rel = relevant_counts(codes, rows, gallery)
    pos, valid = relevant_index(codes, rows, gallery, cols)
    flat = pos + (np.arange(rows.size) * cols.size)[:, None]
    groups = list(rank_relevant(pack_keys(D, tags, codes.size), flat, valid, n_rel, single=True))
    assert len(groups) == 1
    group, ranking = groups[0]
    full = rank_rows(D, tags, n_rel, codes.size)
    np.testing.assert_array_equal(ranking.average_precision(), full.average_precision()[group])
    np.testing.assert_array_equal(ranking.interpolated_pr(np.linspace(0, 1, 11)),
                                  full.interpolated_pr(np.linspace(0, 1, 11))[group])
