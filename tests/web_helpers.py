"""Helpers of the dashboard tests: a small computed dataset with a finished analysis, built in-process through the
real jobs (no worker needed).

12 SHREC'11 meshes (3 classes x 4); one class label and one mesh name are hostile HTML, so every page and the
report must show them as text.
"""

from __future__ import annotations

from dataclasses import dataclass

from tests.helpers import shrec_subset, unique_name

HOSTILE_LABEL = '<img src=x onerror="alert(1)">'
HOSTILE_NAME = "<script>alert(2)</script>.obj"


@dataclass
class WebData:
    dataset_id: int
    dataset_name: str
    mesh_ids: list[int]
    analysis_id: int


def build_web_data(settings, *, n_classes: int = 3, per_class: int = 4) -> WebData:
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.tasks import analysis_parameters, compute_mesh_job, run_analysis_job

    files = shrec_subset(n_classes, per_class)
    hostile_class = files[0][1]
    name = unique_name("web")
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, name)
        ids = []
        for i, (path, label) in enumerate(files):
            mesh_name = HOSTILE_NAME if i == 1 else path.name
            shown = HOSTILE_LABEL if label == hostile_class else label
            mesh = repo.add_mesh(session, dataset, path.read_bytes(), name=mesh_name, fmt=path.suffix[1:].lower(),
                                 label=shown)
            ids.append(mesh.id)
        session.flush()
        dataset_id = dataset.id
    for mesh_id in ids:
        assert compute_mesh_job(mesh_id, settings=settings) == "done"
    with session_scope(settings) as session:
        params = analysis_parameters(K=settings.k, T=settings.t, hks_c="4pi2", seed=0, n_random=5, use_finished=False)
        analysis_id = repo.create_analysis(session, repo.get_dataset(session, name), params).id
    run_analysis_job(analysis_id, settings=settings)
    return WebData(dataset_id, name, ids, analysis_id)

