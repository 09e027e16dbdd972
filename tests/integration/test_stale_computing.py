"""A mesh left 'computing' after its Celery message was lost (broker restarted without persistence) is sent again
by `scalescope compute` once it is older than the visibility timeout; a mesh a live worker holds is not."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import update

from tests.helpers import ellipsoid_off, unique_name

pytestmark = pytest.mark.services


def test_only_stale_computing_meshes_are_selected_again(pg_settings):
    from service.pipeline import descriptor_grid, descriptor_keys
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Mesh, utcnow

    keys = descriptor_keys(descriptor_grid(100, 32), "4pi2")
    with session_scope(pg_settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("stale"))
        queued, fresh, stale = (repo.add_mesh(session, dataset, ellipsoid_off(seed=2000 + i), name=f"m{i}.off",
                                              fmt="off").id for i in range(3))
        dataset_id = dataset.id
    with session_scope(pg_settings) as session:
        repo.set_mesh_status(session, fresh, "computing")
        repo.set_mesh_status(session, stale, "computing")
        session.execute(update(Mesh).where(Mesh.id == stale).values(updated_at=utcnow() - timedelta(hours=2)))
    cutoff = utcnow() - timedelta(minutes=30)
    with session_scope(pg_settings) as session:
        assert repo.meshes_to_compute(session, dataset_id, keys, statuses=["queued"]) == [queued]
        assert repo.meshes_to_compute(session, dataset_id, keys, statuses=["queued"],
                                      stale_computing_before=cutoff) == [queued, stale]
