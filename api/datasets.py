"""Datasets: create, list, show (with mesh counts by status), delete; visibility and sharing (``service.access``)."""

from __future__ import annotations

from api import schemas
from api.openapi import BEARER, LOCATION, Blueprint, get, keyed
from api.paging import fetch_limit, keyset_links, keyset_page
from api.problems import Problem
from api.serialize import dataset_doc
from api.state import current_caller, current_principal, db
from service import access
from service.storage import repository as repo

blp = Blueprint("datasets", __name__, description="Named collections of meshes")


def require_dataset(session, dataset_id: int, need: str = "read"):
    """The dataset if the request's caller may ``need`` it (read | write | manage): 404 ``dataset_not_found``
    when it does not exist or is someone else's private dataset, 403 ``forbidden`` when it may read but not
    ``need`` it (``service.access``)."""
    principal = current_caller() if need != "read" else current_principal()
    return access.require_dataset(session, principal, dataset_id, need)


def _doc(session, dataset) -> dict:
    owner = repo.key_names(session, [dataset.owner_key_id]).get(dataset.owner_key_id)
    return dataset_doc(dataset, repo.status_counts(session, [dataset.id])[dataset.id], owner)


@keyed(blp, "POST", "/api/v1/datasets", schemas.Dataset, body=schemas.DatasetCreate, status=201,
       errors=(401, 403, 409), headers=LOCATION)
def create_dataset(body):
    """Create an empty dataset owned by the caller's key (writers and admins; 403 for a reader); 409 if the name
    is taken. `visibility` is `team` until changed with `PATCH`."""
    caller = current_caller()
    access.require_create(caller)
    with db() as session:
        # 409 duplicate_dataset, also for a concurrent one
        dataset = repo.create_dataset(session, body["name"], owner_key_id=caller.key_id)
        repo.set_dataset_defaults(session, dataset, repair=body.get("repair", ...), laplacian=body.get("laplacian"))
        session.flush()
        doc = _doc(session, dataset)
    return doc, 201, {"Location": f"/api/v1/datasets/{doc['id']}"}


@get(blp, "/api/v1/datasets", schemas.DatasetList, query=schemas.DatasetListQuery)
def list_datasets(args):
    """Datasets by id with their mesh counts by status: every one the caller may read (private datasets of
    others are left out), or keyset pages with `limit` (and `after`); `name` selects one by name. Keyset pages
    answer with an RFC 8288 `Link` header to the next page."""
    limit = args.get("limit")
    principal = current_principal()
    with db() as session:
        datasets, next_after = keyset_page(repo.list_datasets(session, name=args.get("name"), after=args.get("after"),
                                                              limit=fetch_limit(limit), by_id=True,
                                                              where=access.readable_clause(principal)),
                                           limit, key=lambda d: d.id)
        counts = repo.status_counts(session, [d.id for d in datasets])
        owners = repo.key_names(session, [d.owner_key_id for d in datasets])
        items = [dataset_doc(d, counts[d.id], owners.get(d.owner_key_id)) for d in datasets]
    if limit is None:
        return {"items": items}
    return {"items": items, "next_after": next_after}, 200, keyset_links(next_after, limit)


@get(blp, "/api/v1/datasets/<id:dataset_id>", schemas.Dataset, errors=(404,))
def show_dataset(dataset_id: int):
    """One dataset with its mesh counts by status (queued, computing, done, failed, total), owner and visibility."""
    with db() as session:
        return _doc(session, require_dataset(session, dataset_id))


@keyed(blp, "PATCH", "/api/v1/datasets/<id:dataset_id>", schemas.Dataset, body=schemas.DatasetPatch,
       errors=(401, 403, 404))
def update_dataset(body, dataset_id: int):
    """Change the visibility (`team` | `private`): its owner or an admin (403 for others who may read it)."""
    with db() as session:
        dataset = require_dataset(session, dataset_id, "manage")
        repo.set_dataset_access(session, dataset, visibility=body["visibility"])
        return _doc(session, dataset)


@keyed(blp, "DELETE", "/api/v1/datasets/<id:dataset_id>", status=204, errors=(401, 403, 404, 409))
def delete_dataset(dataset_id: int):
    """Delete the dataset and everything in it (meshes, spectra, descriptors, analyses, figures): its owner or an
    admin. 409 while one of its analyses is queued or running."""
    with db() as session:
        require_dataset(session, dataset_id, "manage")
        busy = [a.id for a in repo.analysis_summaries(session, dataset_id) if a.status in ("queued", "running")]
        if busy:
            raise Problem(409, f"dataset {dataset_id} has analyses {busy[:10]} queued or running: delete it once "
                               "they are done or failed", code="analysis_running")
        repo.delete_dataset(session, dataset_id)
    return ""


@get(blp, "/api/v1/datasets/<id:dataset_id>/grants", schemas.GrantList, errors=(401, 403, 404))
@blp.doc(security=BEARER)
def list_grants(dataset_id: int):
    """The keys the dataset is shared with (its owner or an admin)."""
    current_caller()
    with db() as session:
        require_dataset(session, dataset_id, "manage")
        return {"items": [{"key": name, "role": role, "created_at": at}
                          for name, role, at in repo.dataset_grants(session, dataset_id)]}


def _grantee(session, key_name: str):
    row = repo.get_api_key_by_name(session, key_name)
    if row is None:
        raise Problem(404, f"no API key named {key_name!r}", code="api_key_not_found")
    return row


@keyed(blp, "PUT", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>", status=204, errors=(401, 403, 404))
def grant(dataset_id: int, key_name: str):
    """Share the dataset with the key named `key_name`: it may read it (even when private) and, if it is a writer,
    write into it. Its owner or an admin; idempotent."""
    with db() as session:
        require_dataset(session, dataset_id, "manage")
        repo.grant_dataset(session, dataset_id, _grantee(session, key_name).id)
    return ""


@keyed(blp, "DELETE", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>", status=204, errors=(401, 403, 404))
def ungrant(dataset_id: int, key_name: str):
    """Stop sharing the dataset with that key (its owner or an admin); 404 when it was not shared with it."""
    with db() as session:
        require_dataset(session, dataset_id, "manage")
        if not repo.revoke_grant(session, dataset_id, _grantee(session, key_name).id):
            raise Problem(404, f"dataset {dataset_id} is not shared with {key_name!r}", code="grant_not_found")
    return ""


# ---------------------------------------------------------------- mesh quality and the defaults of new uploads


@keyed(blp, "PATCH", "/api/v1/datasets/<id:dataset_id>/defaults", schemas.Dataset, body=schemas.DatasetUpdate,
       errors=(400, 401, 403, 404))
def update_defaults(body, dataset_id: int):
    """Change the `repair` policy and/or `laplacian` that new uploads without those fields take (meshes stored
    already keep theirs: `scalescope compute --repair/--laplacian` recomputes them). Its writers."""
    with db() as session:
        dataset = require_dataset(session, dataset_id, "write")
        repo.set_dataset_defaults(session, dataset, repair=body.get("repair", ...), laplacian=body.get("laplacian"))
        return _doc(session, dataset)


@get(blp, "/api/v1/datasets/<id:dataset_id>/quality", schemas.DatasetQuality, errors=(404,))
def dataset_quality(dataset_id: int):
    """The dataset's mesh defects at a glance: meshes per defect flag, how many carry any, how many were
    repaired (and asked to be), per Laplacian, and the refused (failed) ones per error code."""
    with db() as session:
        require_dataset(session, dataset_id)
        return repo.quality_summary(session, dataset_id)
