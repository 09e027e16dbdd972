"""The quality measures on the 700 meshes of the shared sets (SHREC'11 simplified, FAUST 5k): all clean."""

from __future__ import annotations

import pytest

from service.quality import measure_quality
from tests.helpers import shared_dataset


@pytest.mark.shared
def test_shrec11_and_faust_meshes_are_clean():
    from service.mesh import read_mesh_file

    for name, pattern in (("shrec11-simplified", "*.obj"), ("faust-5k", "*.off")):
        paths = sorted((shared_dataset(name) / "meshes").glob(pattern))
        assert len(paths) in (600, 100)
        self_contact = 0
        for path in paths:
            record = measure_quality(*read_mesh_file(path)[:2])
            assert record["flags"] == [], (path.name, record)
            self_contact += record["self_contact_vertices"] > 0
        if name == "faust-5k":  # the documented exception: 77 meshes touch themselves at one point (a sole)
            assert self_contact == 77

