"""Datasets: create, list, show (with mesh counts by status)."""

from __future__ import annotations

from api import schemas
from api.openapi import BEARER, Blueprint, error_responses, get
from api.paging import fetch_limit, keyset_links, keyset_page
from api.serialize import dataset_doc
from api.state import db, key_required
from service.storage import repository as repo

blp = Blueprint("datasets", __name__, description="Named collections of meshes")

require_dataset = repo.require_dataset_by_id  # 404 dataset_not_found through the core error handler


@blp.route("/api/v1/datasets", methods=["POST"])
@key_required
@blp.doc(security=BEARER)
@blp.arguments(schemas.DatasetCreate)
@blp.response(201, schemas.Dataset, headers={"Location": {"schema": {"type": "string"}}})
@error_responses(blp, 401, 409)
def create_dataset(body):
    """Create an empty dataset; 409 if the name is taken."""
    with db() as session:
        dataset = repo.create_dataset(session, body["name"])  # 409 duplicate_dataset, also for a concurrent one
        session.flush()
        doc = dataset_doc(dataset, repo.status_counts(session, [dataset.id])[dataset.id])
    return doc, 201, {"Location": f"/api/v1/datasets/{doc['id']}"}


@get(blp, "/api/v1/datasets", schemas.DatasetList, query=schemas.DatasetListQuery)
def list_datasets(args):
    """Datasets by id with their mesh counts by status: every one, or keyset pages with `limit` (and `after`);
    `name` selects one by name. Keyset pages answer with an RFC 8288 `Link` header to the next page."""
    limit = args.get("limit")
    with db() as session:
        datasets, next_after = keyset_page(repo.list_datasets(session, name=args.get("name"), after=args.get("after"),
                                                              limit=fetch_limit(limit), by_id=True),
                                           limit, key=lambda d: d.id)
        counts = repo.status_counts(session, [d.id for d in datasets])
        items = [dataset_doc(d, counts[d.id]) for d in datasets]
    if limit is None:
        return {"items": items}
    return {"items": items, "next_after": next_after}, 200, keyset_links(next_after, limit)


@get(blp, "/api/v1/datasets/<id:dataset_id>", schemas.Dataset, errors=(404,))
def show_dataset(dataset_id: int):
    """One dataset with its mesh counts by status (queued, computing, done, failed, total)."""
    with db() as session:
        dataset = require_dataset(session, dataset_id)
        return dataset_doc(dataset, repo.status_counts(session, [dataset_id])[dataset_id])
