"""marshmallow schemas of every request and response: they validate input and generate /openapi.json."""

from __future__ import annotations

import marshmallow as ma
from flask_smorest.fields import Upload
from marshmallow import fields, validate
from werkzeug.datastructures import FileStorage

from service import descriptors as _descriptors
from service.analysis.request import DEFAULTS as _REQUEST
from service.analysis.request import MIN_N_BOOT
from service.laplacian import LAPLACIANS
from service.storage.models import MESH_STATUSES

DESCRIPTOR_KINDS = tuple(_descriptors.KINDS)
HKS_CONSTANTS = tuple(_descriptors.HKS_CONSTANTS)
WKS_SIGMA_RULES = tuple(_descriptors.WKS_SIGMA_RULES)
MAX_K_NEIGHBORS = 1000
MAX_BATCH_QUERIES = 1000


class FileField(Upload):
    """An uploaded file part; a plain text field of the same name is a 400, not a crash later."""

    def _deserialize(self, value, attr, data, **kwargs):
        if not isinstance(value, FileStorage):
            raise ma.ValidationError("must be a file part (multipart/form-data with a filename)")
        return value


class Int(fields.Integer):
    """An integer of a request: a JSON integer or (query string) its digits; 2.5, 2.0 and true are refused
    (marshmallow's Integer would take 2.5 as 2 and true as 1)."""

    def _validated(self, value):
        if isinstance(value, (bool, float)):
            raise self.make_error("invalid", input=value)
        return super()._validated(value)


def _printable(value: str) -> None:
    # Names and labels end up in reports and logs: no control characters, no surrounding blanks.
    if not value.isprintable() or value != value.strip() or not value:
        raise ma.ValidationError("must be non-empty printable text without leading or trailing blanks")


class Problem(ma.Schema):
    """RFC 9457 problem document (``application/problem+json``)."""

    type = fields.String(required=True, metadata={"description": "URI naming the kind of error"})
    title = fields.String(required=True)
    status = fields.Integer(required=True)
    detail = fields.String(required=True, metadata={"description": "what exactly was wrong"})
    code = fields.String(metadata={"description": "stable machine-readable code (service.errors codes)"})
    request_id = fields.String()
    errors = fields.Dict(metadata={"description": "validation messages by field (400)"})
    existing_id = fields.Integer(metadata={"description": "409 duplicate: the id of the stored mesh"})


# ---------------------------------------------------------------- datasets
_REPAIR_HELP = ("the repair policy: true (the default policy), false / null (the paper's path, no processing) or a "
                "policy object {weld_tolerance (fraction of the bounding-box diagonal, default 1e-6), "
                "min_component_share (drop components below this area share, default 0.01; 0 keeps all), "
                "split_non_manifold (default true)}")
_LAPLACIAN_HELP = ("cotan (the paper's cotangent Laplacian) or robust (Sharp & Crane 2020: non-manifold meshes and "
                   "point clouds)")


class RepairField(fields.Raw):
    """true / false / null / a policy object (JSON), or in a multipart form the text "true", "false" or a JSON
    object; deserialised to the stored policy document (None = no repair)."""

    def _deserialize(self, value, attr, data, **kwargs):
        import json

        from service.errors import ScaleScopeError
        from service.usecases import repair_document

        if isinstance(value, str):
            text = value.strip()
            if text.lower() in ("true", "false", "null", ""):
                value = {"true": True}.get(text.lower(), None)
            else:
                try:
                    value = json.loads(text)
                except ValueError as exc:
                    raise ma.ValidationError('must be "true", "false" or a JSON policy object') from exc
        if value is not None and not isinstance(value, (bool, dict)):
            raise ma.ValidationError("must be true, false, null or a policy object")
        try:
            return repair_document(value)
        except ScaleScopeError as exc:
            raise ma.ValidationError(exc.detail) from exc


class RepairPolicy(ma.Schema):
    weld_tolerance = fields.Float(required=True, metadata={
        "description": "weld vertices closer than this fraction of the bounding-box diagonal (after exact welding)"})
    min_component_share = fields.Float(required=True, metadata={
        "description": "drop connected components below this share of the total area (0: keep all)"})
    split_non_manifold = fields.Boolean(required=True, metadata={"description": "split non-manifold edges and "
                                                                                "vertices"})

    class Meta:
        unknown = ma.INCLUDE


class DatasetCreate(ma.Schema):
    name = fields.String(required=True, validate=[validate.Length(1, 200), _printable])
    repair = RepairField(allow_none=True, metadata={"description": "default for new uploads: " + _REPAIR_HELP})
    laplacian = fields.String(validate=validate.OneOf(LAPLACIANS),
                              metadata={"description": "default for new uploads: " + _LAPLACIAN_HELP})


class DatasetUpdate(ma.Schema):
    repair = RepairField(allow_none=True, metadata={"description": "default for new uploads: " + _REPAIR_HELP})
    laplacian = fields.String(validate=validate.OneOf(LAPLACIANS),
                              metadata={"description": "default for new uploads: " + _LAPLACIAN_HELP})


class DatasetQuality(ma.Schema):
    n_meshes = fields.Integer(required=True, metadata={"description": "meshes with a file"})
    n_measured = fields.Integer(required=True, metadata={"description": "meshes whose file could be measured"})
    n_flagged = fields.Integer(required=True, metadata={"description": "meshes with at least one defect flag"})
    counts = fields.Dict(keys=fields.String(), values=fields.Integer(), required=True,
                         metadata={"description": "meshes per defect flag (service.quality.QUALITY_FLAGS)"})
    repair_requested = fields.Integer(required=True, metadata={"description": "meshes computed with a repair "
                                                                              "policy"})
    repaired = fields.Integer(required=True, metadata={"description": "meshes whose repair changed something"})
    laplacian = fields.Dict(keys=fields.String(), values=fields.Integer(), required=True,
                            metadata={"description": "meshes per Laplacian (cotan, robust)"})
    failed = fields.Dict(keys=fields.String(), values=fields.Integer(), required=True,
                         metadata={"description": "failed (refused) meshes per error code"})


# meshes of a dataset by status (queued, computing, done, failed) and in all
StatusCounts = ma.Schema.from_dict({name: fields.Integer(required=True) for name in (*MESH_STATUSES, "total")},
                                   name="StatusCounts")


class Dataset(ma.Schema):
    id = fields.Integer(required=True)
    name = fields.String(required=True)
    created_at = fields.DateTime(required=True)
    counts = fields.Nested(StatusCounts, required=True, metadata={"description": "meshes by status"})
    repair = fields.Nested(RepairPolicy, allow_none=True, metadata={
        "description": "the repair policy new uploads take (null: the paper's path, no processing)"})
    laplacian = fields.String(validate=validate.OneOf(LAPLACIANS),
                              metadata={"description": "the Laplacian new uploads take: " + _LAPLACIAN_HELP})
    owner = fields.String(allow_none=True, metadata={
        "description": "name of the key that owns it (null: the operator, created through the CLI)"})
    visibility = fields.String(validate=validate.OneOf(("team", "private")), metadata={
        "description": "team: every key (and anonymous readers when reads are open) may read it; private: its "
                       "owner, the keys it is shared with and admins only (others get 404)"})


class DatasetPatch(ma.Schema):
    visibility = fields.String(required=True, validate=validate.OneOf(("team", "private")))


class Grant(ma.Schema):
    key = fields.String(required=True, metadata={"description": "the key's name"})
    role = fields.String(required=True, metadata={"description": "reader (reads only), writer or admin"})
    created_at = fields.DateTime(required=True)


class GrantList(ma.Schema):
    items = fields.List(fields.Nested(Grant), required=True)


class DatasetList(ma.Schema):
    items = fields.List(fields.Nested(Dataset), required=True)
    next_after = fields.Integer(allow_none=True, metadata={
        "description": "with `limit`: the `after` of the next page (null on the last page); also in the Link header"})


class DatasetListQuery(ma.Schema):
    name = fields.String(validate=validate.Length(1, 200), metadata={"description": "only the dataset of this name"})
    after = Int(validate=validate.Range(min=0, max=2**31 - 1),
                metadata={"description": "keyset: datasets with id > after"})
    limit = Int(validate=validate.Range(min=1, max=500),
                metadata={"description": "keyset page size (datasets by id); without it every dataset"})


# ---------------------------------------------------------------- meshes
class EigenSummary(ma.Schema):
    k_max = fields.Integer(required=True)
    count = fields.Integer(required=True)
    min = fields.Float(required=True)
    max = fields.Float(required=True)
    first = fields.List(fields.Float(), required=True, metadata={"description": "the 10 smallest eigenvalues"})
    solver = fields.String(required=True)
    seconds = fields.Float(required=True)
    residual = fields.Float(allow_none=True, required=True, metadata={
        "description": "eigenpair certificate: max_i ||L phi_i - lambda_i M phi_i||_{M^-1} / lambda_K of the solve "
                       "(bound 1e-6; null for spectra stored before the certificate existed)"})
    orthonormality = fields.Float(allow_none=True, required=True, metadata={
        "description": "eigenpair certificate: ||Phi^T M Phi - I||_max of the solve (bound 1e-8; null before)"})


class Mesh(ma.Schema):
    id = fields.Integer(required=True)
    dataset_id = fields.Integer(required=True)
    name = fields.String(required=True)
    label = fields.String(allow_none=True, required=True, metadata={"description": "class label"})
    sha256 = fields.String(allow_none=True, required=True,
                           metadata={"description": "null for a descriptor-only shape (imported, no file)"})
    format = fields.String(allow_none=True, required=True,
                           metadata={"description": "null for a descriptor-only shape (imported, no file)"})
    status = fields.String(required=True, validate=validate.OneOf(("queued", "computing", "done", "failed")))
    error = fields.String(allow_none=True, required=True)
    error_code = fields.String(allow_none=True, required=True, metadata={"description": (
        "why a mesh is failed: a mesh error code (parse_error, too_few_vertices, non_finite_coordinates, ...), "
        "solver_failed, worker_lost (a poison mesh), time_limit (SCALESCOPE_TASK_TIME_LIMIT), transient_error "
        "(the database or broker stayed unreachable through the retries) or internal_error (a bug: see `error`)")})
    n_vertices = fields.Integer(allow_none=True, required=True)
    n_faces = fields.Integer(allow_none=True, required=True)
    area = fields.Float(allow_none=True, required=True)
    position = fields.Integer(required=True, metadata={"description": "upload order within the dataset"})
    created_at = fields.DateTime(required=True)
    updated_at = fields.DateTime(required=True)
    eigenvalues = fields.Nested(EigenSummary, allow_none=True, metadata={"description": "null until computed"})
    descriptors = fields.List(fields.String(), metadata={"description": "stored descriptor parameter keys"})
    quality = fields.Dict(allow_none=True, metadata={"description": (
        "the defects of the file as stored (service.quality.measure_quality): n_vertices, n_faces, components, "
        "largest_component_area_share, boundary_edges, boundary_loops, non_manifold_edges, non_manifold_vertices, "
        "duplicate_faces, zero_area_faces, unreferenced_vertices, coincident_vertices, soup, "
        "inconsistent_orientation, point_cloud and flags (sorted defect names); null when it cannot be parsed")})
    repair = fields.Nested(RepairPolicy, allow_none=True, metadata={
        "description": "the requested repair policy (null: the paper's path, no processing)"})
    repair_log = fields.Dict(allow_none=True, metadata={"description": (
        "what repair changed on the geometry the spectrum was computed on: policy, tolerance (absolute weld "
        "distance), steps [{step, changed}], n_vertices and n_faces [before, after]; null when not repaired")})
    laplacian = fields.String(validate=validate.OneOf(LAPLACIANS), metadata={"description": _LAPLACIAN_HELP})


class MeshPage(ma.Schema):
    items = fields.List(fields.Nested(Mesh), required=True)
    total = fields.Integer(metadata={"description": "page-number mode only (keyset pages count nothing)"})
    page = fields.Integer(metadata={"description": "page-number mode only"})
    per_page = fields.Integer(metadata={"description": "page-number mode only"})
    limit = fields.Integer(metadata={"description": "keyset mode only"})
    next_after = fields.Integer(allow_none=True, metadata={
        "description": "keyset mode: the `after` of the next page (null on the last page); also in the Link header"})


class MeshListQuery(ma.Schema):
    page = Int(load_default=1, validate=validate.Range(min=1, max=1_000_000))
    per_page = Int(load_default=50, validate=validate.Range(min=1, max=500))
    after = Int(validate=validate.Range(min=-1, max=2**31 - 1), metadata={
        "description": "keyset pagination: meshes with upload position > after (-1 or absent: from the start); "
                       "with `after` or `limit` the page costs no COUNT and no OFFSET"})
    limit = Int(validate=validate.Range(min=1, max=500), metadata={"description": "keyset page size"})
    name = fields.String(validate=validate.Length(1, 500), metadata={"description": "only meshes of this name"})
    sha256 = fields.String(validate=validate.Regexp(r"^[0-9a-f]{64}$"),
                           metadata={"description": "only the mesh with this content hash (lowercase hex)"})
    label = fields.String(data_key="class", validate=validate.Length(1, 200), metadata={"description": "class"})
    status = fields.String(validate=validate.OneOf(("queued", "computing", "done", "failed")))
    flag = fields.String(validate=validate.Length(1, 64), metadata={
        "description": "only meshes whose quality carries this defect flag (e.g. boundary, soup, point_cloud)"})


class MeshUpload(ma.Schema):
    file = fields.List(FileField(), required=True, validate=validate.Length(min=1, max=100),
                       metadata={"description": "one or more mesh files (OFF, OBJ, PLY, STL, GLB)"})
    label = fields.String(validate=[validate.Length(1, 200), _printable],
                          metadata={"description": "class label applied to every file of the request"})
    repair = RepairField(allow_none=True, metadata={"description": "for every file of the request (default: the "
                                                                   "dataset's): " + _REPAIR_HELP})
    laplacian = fields.String(validate=validate.OneOf(LAPLACIANS), metadata={
        "description": "for every file of the request (default: the dataset's): " + _LAPLACIAN_HELP})


class MeshPatch(ma.Schema):
    label = fields.String(required=True, allow_none=True, validate=[validate.Length(1, 200), _printable],
                          metadata={"description": "the new class label (null: unlabelled)"})


class UploadAccepted(ma.Schema):
    id = fields.Integer(required=True, metadata={"description": "the first uploaded mesh (see Location)"})
    meshes = fields.List(fields.Nested(Mesh), required=True)


# ---------------------------------------------------------------- imported descriptor sets
class DescriptorUpload(ma.Schema):
    file = FileField(required=True, metadata={"description": "the .npz: names (N,), labels (N,), X (N, D), "
                                                             "optional scales (D,)"})
    name = fields.String(required=True, validate=validate.Length(1, 128),
                         metadata={"description": "the descriptor's NAME (an earlier NAME is replaced)"})


class DescriptorSet(ma.Schema):
    id = fields.Integer(required=True)
    dataset_id = fields.Integer(required=True)
    name = fields.String(required=True)
    source = fields.String(required=True, metadata={"description": "import"})
    n_shapes = fields.Integer(required=True, metadata={"description": "N, rows of the matrix"})
    n_dims = fields.Integer(required=True, metadata={"description": "D, dimensions"})
    n_scales = fields.Integer(required=True, metadata={"description": "S, number of scales"})
    scales = fields.List(fields.Integer(), required=True, metadata={"description": "(D,) scale of each dimension"})
    created_at = fields.DateTime(required=True)
    updated_at = fields.DateTime(required=True)


class DescriptorImported(DescriptorSet):
    matched = fields.Integer(required=True, metadata={"description": "rows attached to shapes already stored"})
    created = fields.Integer(required=True, metadata={"description": "new descriptor-only shapes (no file)"})
    removed = fields.Integer(required=True,
                             metadata={"description": "descriptor-only shapes of the replaced set not in the file"})
    replaced = fields.Boolean(required=True, metadata={"description": "an earlier set of this NAME was replaced"})


class DescriptorSetList(ma.Schema):
    items = fields.List(fields.Nested(DescriptorSet), required=True)


# ---------------------------------------------------------------- neighbours and search
class NeighborParameters(ma.Schema):
    k = Int(load_default=10, validate=validate.Range(min=1, max=MAX_K_NEIGHBORS))
    descriptor = fields.String(
        load_default="WKS", validate=validate.Length(1, 128),
        metadata={"description": f"a built-in family ({', '.join(_descriptors.FAMILIES)}; with K, T, hks_c, "
                                 "wks_sigma) or the NAME of a descriptor set imported into the dataset"})
    weights = fields.String(
        load_default="uniform",
        validate=validate.Length(1, 4000),
        metadata={"description": "`uniform`, `saliency:<analysis id>` or one comma-separated non-negative number "
                                 "per scale"},
    )
    K = Int(validate=validate.Range(min=2, max=10_000), metadata={"description": "default: settings.k"})
    T = Int(validate=validate.Range(min=2, max=1024), metadata={"description": "default: settings.t"})
    hks_c = fields.String(load_default="4pi2", validate=validate.OneOf(HKS_CONSTANTS))
    wks_sigma = fields.String(load_default="paper", validate=validate.OneOf(WKS_SIGMA_RULES))


class NeighborsQuery(NeighborParameters):
    pass


class BatchQuery(ma.Schema):
    id = Int(validate=validate.Range(min=1, max=2**31 - 1),
                        metadata={"description": "a stored shape of the dataset (never its own neighbour)"})
    vector = fields.List(fields.Float(allow_nan=True), validate=validate.Length(min=1, max=100_000),
                         metadata={"description": "a raw descriptor of the descriptor's length D"})

    @ma.validates_schema
    def _one_of(self, data, **kwargs):
        if ("id" in data) == ("vector" in data):
            raise ma.ValidationError("each query is either {\"id\": mesh id} or {\"vector\": [D numbers]}")


class NeighborsBatch(NeighborParameters):
    queries = fields.List(fields.Nested(BatchQuery), required=True, validate=validate.Length(min=1),
                          metadata={"description": f"at most {MAX_BATCH_QUERIES} queries, answered in order"})


class SearchQuery(NeighborsQuery):
    dataset = Int(required=True, validate=validate.Range(min=1, max=2**31 - 1),
                             metadata={"description": "the dataset whose shapes are searched"})


class SearchUpload(ma.Schema):
    file = FileField(required=True, metadata={"description": "the query mesh (not stored)"})


class Neighbor(ma.Schema):
    rank = fields.Integer(required=True)
    id = fields.Integer(required=True)
    name = fields.String(required=True)
    label = fields.String(data_key="class", allow_none=True, required=True)
    distance = fields.Float(required=True)


class WeightsInfo(ma.Schema):
    kind = fields.String(required=True, validate=validate.OneOf(("uniform", "saliency", "explicit")))
    analysis_id = fields.Integer(allow_none=True)
    values = fields.List(fields.Float(), required=True, metadata={"description": "one weight per scale (T)"})


class NeighborAnswer(ma.Schema):
    query = fields.Dict(required=True, metadata={"description": "the query's mesh id/name, or its index in the batch"})
    neighbors = fields.List(fields.Nested(Neighbor), required=True, metadata={"description": "nearest first"})


class _NeighborsContext(ma.Schema):
    """What every neighbours answer states: where it searched, with which descriptor and weights."""

    dataset_id = fields.Integer(required=True)
    descriptor = fields.String(required=True)
    parameters = fields.String(required=True, metadata={"description": "descriptor parameter key"})
    weights = fields.Nested(WeightsInfo, required=True)
    collection_size = fields.Integer(required=True, metadata={"description": "shapes compared"})


class Neighbors(_NeighborsContext):
    query = fields.Dict(required=True, metadata={"description": "the stored mesh id, or the uploaded file name"})
    neighbors = fields.List(fields.Nested(Neighbor), required=True, metadata={"description": "nearest first"})


class NeighborsBatchResult(_NeighborsContext):
    results = fields.List(fields.Nested(NeighborAnswer), required=True, metadata={"description": "in query order"})


# ---------------------------------------------------------------- analyses
def _n_boot_valid(value: int) -> None:
    if 0 < value < MIN_N_BOOT:
        raise ma.ValidationError(f"n_boot must be 0 (no intervals) or at least {MIN_N_BOOT}")


class AnalysisCreate(ma.Schema):
    descriptor = fields.String(load_default="WKS", validate=validate.OneOf(DESCRIPTOR_KINDS),
                               metadata={"description": "ignored (kept for older clients): the descriptors are "
                                                        "`descriptors` and `primary`"})
    K = Int(validate=validate.Range(min=2, max=10_000), metadata={"description": "default: settings.k"})
    T = Int(validate=validate.Range(min=3, max=1024), metadata={"description": "default: settings.t"})
    hks_c = fields.String(load_default=_REQUEST.hks_c, validate=validate.OneOf(HKS_CONSTANTS))
    seed = Int(load_default=_REQUEST.seed, validate=validate.Range(min=0, max=2**31 - 1))
    n_random = Int(load_default=_REQUEST.n_random, validate=validate.Range(min=1, max=10_000))  # the suite needs >= 1
    n_boot = Int(
        load_default=_REQUEST.n_boot,
        validate=[validate.Range(min=0, max=100_000), _n_boot_valid],
        metadata={"description": "bootstrap resamples for intervals and three-way claim verdicts (0: none); "
                                 "seeded from `seed`"})
    use_finished = fields.Boolean(load_default=_REQUEST.use_finished,
                                  metadata={"description": "run on the finished meshes while others compute"})
    descriptors = fields.List(fields.String(validate=validate.Length(min=1, max=128)), load_default=None,
                              validate=validate.Length(min=1, max=16),
                              metadata={"description": "descriptor NAMEs to audit (HKS, WKS or imported sets); "
                                                       "default HKS and WKS"})
    primary = fields.String(load_default=None, validate=validate.Length(min=1, max=128),
                            metadata={"description": "the descriptor that gets fingerprints, overlap, robustness, "
                                                     "interactions and Shapley (default WKS when listed, else the "
                                                     "last one)"})
    exact_budget = fields.Float(load_default=None, validate=validate.Range(min=1.0),
                                metadata={"description": "query x gallery x variant units up to which interactions "
                                                         "and Shapley are exact (default 2e10)"})
    laplacian = fields.String(load_default=_REQUEST.laplacian, validate=validate.OneOf(LAPLACIANS), metadata={
        "description": "analyse the descriptors of this Laplacian: cotan (the paper's) or robust (the meshes "
                       "computed with it; results.json's config records it)"})


class Analysis(ma.Schema):
    id = fields.Integer(required=True)
    dataset_id = fields.Integer(required=True)
    parameters = fields.Dict(required=True)
    status = fields.String(required=True, validate=validate.OneOf(("queued", "running", "done", "failed")))
    stage = fields.String(allow_none=True, required=True)
    progress = fields.Float(required=True, metadata={"description": "0 to 1"})
    timings = fields.Dict(allow_none=True, required=True)
    error = fields.String(allow_none=True, required=True)
    created_at = fields.DateTime(required=True)
    started_at = fields.DateTime(allow_none=True, required=True)
    finished_at = fields.DateTime(allow_none=True, required=True)
    figures = fields.List(fields.String(), required=True, metadata={"description": "figure names (PNG)"})


class AnalysisResults(ma.Schema):
    """The results document (see the analysis issue: saliency, scale_groups, fingerprints, ...)."""

    class Meta:
        unknown = ma.INCLUDE

    saliency = fields.Dict()
    retrieval = fields.Dict()


class ReportFile(ma.Schema):
    """One stored file of a finished analysis' report: a figure in one format or a table in one format."""

    path = fields.String(required=True, metadata={
        "description": "path relative to the report folder, `figures/<name>.png|pdf|svg` or `tables/<name>.tex|csv`; "
                       "its bytes: GET /api/v1/analyses/<id>/files/<path>"})
    size = fields.Integer(required=True, metadata={"description": "bytes"})
    media_type = fields.String(required=True, metadata={
        "description": "image/png, application/pdf, image/svg+xml, application/x-tex or text/csv"})


# ---------------------------------------------------------------- health
class Liveness(ma.Schema):
    status = fields.String(required=True)


class Readiness(ma.Schema):
    status = fields.String(required=True, validate=validate.OneOf(("ready", "unavailable")))
    checks = fields.Dict(keys=fields.String(), values=fields.String(), required=True)


# ---------------------------------------------------------------- per-vertex signatures, geometry, thumbnails
class SignatureQuery(ma.Schema):
    descriptor = fields.String(load_default="WKS", validate=validate.OneOf(DESCRIPTOR_KINDS),
                               metadata={"description": "the per-vertex descriptor: HKS or WKS"})
    scale = Int(required=True, validate=validate.Range(min=0, max=1023),
                           metadata={"description": "scale index i, 0 <= i < T"})
    K = Int(validate=validate.Range(min=2, max=10_000), metadata={"description": "default: settings.k"})
    T = Int(validate=validate.Range(min=2, max=1024), metadata={"description": "default: settings.t"})
    hks_c = fields.String(load_default="4pi2", validate=validate.OneOf(HKS_CONSTANTS))
    wks_sigma = fields.String(load_default="paper", validate=validate.OneOf(WKS_SIGMA_RULES))
    format = fields.String(validate=validate.OneOf(("json", "binary")),
                           metadata={"description": "`binary`: application/octet-stream, n float32 little-endian; "
                                                    "`json` (default unless Accept prefers application/octet-stream)"})


class Signature(ma.Schema):
    mesh_id = fields.Integer(required=True)
    descriptor = fields.String(required=True)
    parameters = fields.String(required=True, metadata={"description": "descriptor parameter key"})
    scale = fields.Integer(required=True)
    T = fields.Integer(required=True)
    scale_value = fields.Float(allow_none=True, metadata={"description": "HKS time t_i or WKS energy e_i"})
    n_vertices = fields.Integer(required=True)
    min = fields.Float(required=True)
    max = fields.Float(required=True)
    values = fields.List(fields.Float(), required=True,
                         metadata={"description": "one value per vertex, in the stored mesh's vertex order"})
