"""Imported descriptor matrices: upload an .npz as descriptor NAME of a dataset, list a dataset's sets."""

from __future__ import annotations

from api import schemas
from api.datasets import require_dataset
from api.openapi import LOCATION, Blueprint, get, keyed
from api.state import db, rate_limit_uploads, settings
from service.descriptor_files import check_set_name, read_descriptor_file
from service.storage import repository as repo

blp = Blueprint("descriptors", __name__, description="Import your own descriptor matrices (.npz)")


def descriptor_set_doc(row, stats: dict | None = None) -> dict:
    doc = {"id": row.id, "dataset_id": row.dataset_id, "name": row.name, "source": row.source,
           "n_shapes": row.n_shapes, "n_dims": row.n_dims, "n_scales": row.n_scales, "scales": list(row.scales),
           "created_at": row.created_at, "updated_at": row.updated_at}
    if stats is not None:
        doc.update({k: stats[k] for k in ("matched", "created", "removed", "replaced")})
    return doc


@keyed(blp, "POST", "/api/v1/datasets/<id:dataset_id>/descriptors", schemas.DescriptorImported,
       body=schemas.DescriptorUpload, location="multipart", status=201, errors=(400, 401, 403, 404, 413, 422, 429),
       headers=LOCATION)
def import_descriptors(form, dataset_id: int):
    """Import a descriptor matrix (multipart `file` = .npz, `name` = NAME) into the dataset.

    The .npz holds `names` (N,) unique strings, `labels` (N,) strings ('' = unlabelled), `X` (N, D) finite
    float32/float64 and optionally `scales` (D,) integers in [0, S) (default: dimension d belongs to scale
    d mod D/2, D even). Rows are matched by name to the dataset's shapes; other names become descriptor-only
    shapes (no file, status done). An earlier NAME is replaced atomically. Any bad input is a 422 problem (413
    over the upload limit) with a `code` naming it, and nothing is stored.
    """
    cfg = settings()
    with db() as session:
        require_dataset(session, dataset_id, "write")
    name = check_set_name(form["name"])
    rate_limit_uploads(1)
    checked = read_descriptor_file(form["file"].stream, max_bytes=cfg.max_upload_bytes,
                                   max_uncompressed_bytes=cfg.max_npz_uncompressed_bytes)
    stats: dict = {}
    with db() as session:
        dataset = require_dataset(session, dataset_id, "write")
        row = repo.import_descriptor_set(session, dataset, name, checked.names, checked.labels, checked.X,
                                         checked.scales, n_scales=checked.n_scales, stats=stats)
        doc = descriptor_set_doc(row, stats)
    return doc, 201, {"Location": f"/api/v1/datasets/{dataset_id}/descriptors"}


@get(blp, "/api/v1/datasets/<id:dataset_id>/descriptors", schemas.DescriptorSetList, errors=(404,))
def list_descriptors(dataset_id: int):
    """The dataset's imported descriptor sets: name, N shapes, D dimensions, S scales, scale map, source."""
    with db() as session:
        require_dataset(session, dataset_id)
        return {"items": [descriptor_set_doc(r) for r in repo.list_descriptor_sets(session, dataset_id)]}
