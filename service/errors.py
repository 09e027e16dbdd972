"""One exception hierarchy for the core, each error with a stable machine-readable ``code``.

The API maps these to RFC 9457 problem documents (``http_status``), the CLI to messages and exit codes.
"""

from __future__ import annotations


class ScaleScopeError(Exception):
    """Base of every error ScaleScope raises on purpose.

    A subclass declares its ``code`` and, where it differs from its parent's, its ``http_status`` as class
    keywords: ``class MeshError(ScaleScopeError, code="mesh_invalid", http_status=422)``; both stay plain class
    attributes.
    """

    code = "error"
    http_status = 500

    def __init_subclass__(cls, code: str | None = None, http_status: int | None = None, **kwargs):
        super().__init_subclass__(**kwargs)
        if code is not None:
            cls.code = code
        if http_status is not None:
            cls.http_status = http_status

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class MeshError(ScaleScopeError, code="mesh_invalid", http_status=422):
    """A mesh that cannot be used: the message says exactly why."""


class ConfigError(ScaleScopeError, ValueError, code="config_invalid", http_status=500):
    """An environment variable whose value does not parse (the message names the variable)."""


class SolverError(ScaleScopeError, code="solver_failed", http_status=500):
    """The eigensolver failed after every retry."""


class DatasetError(ScaleScopeError, code="dataset_invalid", http_status=400):
    """A dataset folder, labels file or archive that cannot be used."""


class AnalysisError(ScaleScopeError, code="analysis_invalid", http_status=409):
    """An analysis that cannot run on the given collection (too few classes, missing descriptors...)."""


class DuplicateMeshError(ScaleScopeError, code="duplicate_mesh", http_status=409):
    """The same bytes (sha256) are already in this dataset."""

    def __init__(self, detail: str, existing_id: int):
        super().__init__(detail)
        self.existing_id = existing_id


class _KindError(ScaleScopeError):
    """An error about a thing of some ``kind`` (dataset, mesh, ...): with a kind, ``code`` is ``kind_code`` of it."""

    kind_code = "{kind}"

    def __init__(self, detail: str, kind: str | None = None):
        super().__init__(detail)
        self.kind = kind
        if kind:
            self.code = self.kind_code.format(kind=kind)


class NotFoundError(_KindError, code="not_found", http_status=404):
    """A stored thing that does not exist; ``kind`` names it (dataset, mesh, analysis, figure, ...).

    ``code`` is ``<kind>_not_found`` (``mesh_not_found``: the API's public codes) or ``not_found`` without a kind.
    """

    kind_code = "{kind}_not_found"


class ForbiddenError(ScaleScopeError, code="forbidden", http_status=403):
    """The caller may see the thing but not do this to it (a reader writing, a writer outside its datasets).

    Someone else's private dataset is a :class:`NotFoundError` instead: a 403 would say that it exists."""


class DuplicateNameError(_KindError, code="duplicate_name", http_status=409):
    """A name that must be unique (a dataset, an API key) is taken; ``code`` is ``duplicate_<kind>``
    (``duplicate_dataset``) or ``duplicate_name`` without a kind."""

    kind_code = "duplicate_{kind}"


class DescriptorImportError(ScaleScopeError, code="descriptor_invalid", http_status=422):
    """An imported descriptor matrix (.npz) that cannot be used: the message names the problem.

    Nothing is stored when one is raised (an earlier import of the same NAME is untouched).
    """


class DescriptorScalesError(DescriptorImportError, code="descriptor_bad_scales"):
    """``scales`` of the wrong length, out of [0, S), not integers, or a scale without any dimension."""


class DescriptorNameError(DescriptorImportError, code="descriptor_name_invalid"):
    """The NAME of an imported set is empty, too long or unprintable, or matches an existing shape ambiguously."""


class EmptyFileError(MeshError, code="empty_file"):
    """No bytes, or only white space."""


class FileTooLargeError(MeshError, code="file_too_large", http_status=413):
    """More bytes than the limit."""


class UnsupportedFormatError(MeshError, code="unsupported_format", http_status=415):
    """Not a supported format."""


class MeshParseError(MeshError, code="parse_error"):
    """Unparsable, or wrong array shapes."""


class NonTriangularFacesError(MeshError, code="non_triangular_faces"):
    """Faces of other than 3 vertices."""


class NonFiniteCoordinatesError(MeshError, code="non_finite_coordinates"):
    """A NaN or inf coordinate."""


class DegenerateFacesError(MeshError, code="degenerate_faces"):
    """Repeated vertex or zero area."""


class UnreferencedVerticesError(MeshError, code="unreferenced_vertices"):
    """Vertices no face uses."""


class TooFewVerticesError(MeshError, code="too_few_vertices"):
    """Fewer vertices than K + 1."""


class TooManyVerticesError(MeshError, code="too_many_vertices", http_status=413):
    """More vertices than the limit."""


class DisconnectedMeshError(MeshError, code="disconnected_mesh"):
    """Not raised (they are accepted)."""


class PointCloudError(MeshError, code="mesh_point_cloud"):
    """Vertices only, no faces, under the cotangent Laplacian."""


class TriangleSoupError(MeshError, code="mesh_soup"):
    """Unwelded faces that share no vertex."""


class RepairEmptiedMeshError(MeshError, code="repair_left_nothing"):
    """Repair dropped every face."""


class DegeneratePointCloudError(MeshError, code="degenerate_point_cloud"):
    """Points on one line or one point."""


class RobustLaplacianError(MeshError, code="robust_laplacian_failed"):
    """The robust Laplacian library refused the input."""


class CoincidentPointsError(MeshError, code="coincident_points"):
    """A point cloud repeating a point."""


class RepairPolicyError(ScaleScopeError, code="repair_invalid", http_status=422):
    """A repair policy with an unknown key or an out-of-range value."""


class LaplacianError(ScaleScopeError, code="laplacian_invalid", http_status=422):
    """A Laplacian name other than cotan or robust."""


class DescriptorFileNotNpzError(DescriptorImportError, code="descriptor_not_npz"):
    """No file, or not an .npz."""


class DescriptorMissingArrayError(DescriptorImportError, code="descriptor_missing_array"):
    """No X, names or labels."""


class DescriptorArrayError(DescriptorImportError, code="descriptor_bad_array"):
    """An array of wrong rank or dtype."""


class DescriptorLengthMismatchError(DescriptorImportError, code="descriptor_length_mismatch"):
    """Rows != names."""


class DescriptorDuplicateNamesError(DescriptorImportError, code="descriptor_duplicate_names"):
    """A repeated name."""


class DescriptorNonFiniteError(DescriptorImportError, code="descriptor_non_finite"):
    """A NaN or infinite value in X."""


class DescriptorOddDimensionError(DescriptorImportError, code="descriptor_odd_dimension"):
    """Odd D, no scales."""


class DescriptorEmptyScaleError(DescriptorScalesError, code="descriptor_empty_scale"):
    """A scale without dimensions."""


class DescriptorTooFewShapesError(DescriptorImportError, code="descriptor_too_few_shapes"):
    """Fewer than 2 shapes."""


class DescriptorReservedNameError(DescriptorNameError, code="descriptor_reserved_name"):
    """HKS, WKS, SIHKS, ShapeDNA."""


class DescriptorFileTooLargeError(DescriptorImportError, code="file_too_large", http_status=413):
    """More bytes than the limit."""


class DescriptorNpzTooLargeError(DescriptorImportError, code="npz_too_large", http_status=413):
    """An .npz whose members decompress to more than the uncompressed limit (a decompression bomb)."""


class DistanceRangeError(ScaleScopeError, code="distance_out_of_range", http_status=422):
    """A neighbours answer whose distances exceed the float64 range (~1.8e308): the ranking is defined, the
    distances are not representable in JSON; scale the descriptors or the weights down."""
