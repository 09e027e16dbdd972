"""One exception hierarchy for the core, each error with a stable machine-readable ``code``.

The API maps these to RFC 9457 problem documents (``http_status``), the CLI to messages and exit codes.
"""

from __future__ import annotations


class ScaleScopeError(Exception):
    """Base of every error ScaleScope raises on purpose."""

    code = "error"
    http_status = 500

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class MeshError(ScaleScopeError):
    """A mesh that cannot be used: the message says exactly why."""

    code = "mesh_invalid"
    http_status = 422


class EmptyFileError(MeshError):
    code = "empty_file"


class FileTooLargeError(MeshError):
    code = "file_too_large"
    http_status = 413


class UnsupportedFormatError(MeshError):
    code = "unsupported_format"
    http_status = 415


class MeshParseError(MeshError):
    code = "parse_error"


class NonTriangularFacesError(MeshError):
    code = "non_triangular_faces"


class NonFiniteCoordinatesError(MeshError):
    code = "non_finite_coordinates"


class DegenerateFacesError(MeshError):
    code = "degenerate_faces"


class UnreferencedVerticesError(MeshError):
    code = "unreferenced_vertices"


class TooFewVerticesError(MeshError):
    code = "too_few_vertices"


class TooManyVerticesError(MeshError):
    code = "too_many_vertices"
    http_status = 413


class DisconnectedMeshError(MeshError):
    code = "disconnected_mesh"


class SolverError(ScaleScopeError):
    """The eigensolver failed after every retry."""

    code = "solver_failed"
    http_status = 500


class DatasetError(ScaleScopeError):
    """A dataset folder, labels file or archive that cannot be used."""

    code = "dataset_invalid"
    http_status = 400


class AnalysisError(ScaleScopeError):
    """An analysis that cannot run on the given collection (too few classes, missing descriptors...)."""

    code = "analysis_invalid"
    http_status = 409


class DuplicateMeshError(ScaleScopeError):
    """The same bytes (sha256) are already in this dataset."""

    code = "duplicate_mesh"
    http_status = 409

    def __init__(self, detail: str, existing_id: int):
        super().__init__(detail)
        self.existing_id = existing_id


class NotFoundError(ScaleScopeError):
    """A stored dataset, mesh, spectrum or analysis that does not exist."""

    code = "not_found"
    http_status = 404


class DuplicateNameError(ScaleScopeError):
    """A name that must be unique (a dataset, an API key) is taken."""

    code = "duplicate_name"
    http_status = 409


class DescriptorImportError(ScaleScopeError):
    """An imported descriptor matrix (.npz) that cannot be used: the message names the problem.

    Nothing is stored when one is raised (an earlier import of the same NAME is untouched).
    """

    code = "descriptor_invalid"
    http_status = 422


class DescriptorFileNotNpzError(DescriptorImportError):
    code = "descriptor_not_npz"


class DescriptorMissingArrayError(DescriptorImportError):
    code = "descriptor_missing_array"


class DescriptorArrayError(DescriptorImportError):
    """An array of the wrong rank or dtype (e.g. X not 2-D float32/float64, names not strings)."""

    code = "descriptor_bad_array"


class DescriptorLengthMismatchError(DescriptorImportError):
    code = "descriptor_length_mismatch"


class DescriptorDuplicateNamesError(DescriptorImportError):
    code = "descriptor_duplicate_names"


class DescriptorNonFiniteError(DescriptorImportError):
    code = "descriptor_non_finite"


class DescriptorOddDimensionError(DescriptorImportError):
    code = "descriptor_odd_dimension"


class DescriptorScalesError(DescriptorImportError):
    """``scales`` of the wrong length, out of [0, S), not integers, or a scale without any dimension."""

    code = "descriptor_bad_scales"


class DescriptorEmptyScaleError(DescriptorScalesError):
    code = "descriptor_empty_scale"


class DescriptorTooFewShapesError(DescriptorImportError):
    code = "descriptor_too_few_shapes"


class DescriptorNameError(DescriptorImportError):
    """The NAME of an imported set is empty, too long or unprintable, or matches an existing shape ambiguously."""

    code = "descriptor_name_invalid"


class DescriptorReservedNameError(DescriptorNameError):
    """The NAME is a built-in descriptor family (HKS, WKS, SIHKS, ShapeDNA)."""

    code = "descriptor_reserved_name"


class DescriptorFileTooLargeError(DescriptorImportError):
    code = "file_too_large"
    http_status = 413
