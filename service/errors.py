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


class ConfigError(ScaleScopeError):
    """An environment variable whose value does not parse (the message names the variable)."""

    code = "config_invalid"
    http_status = 500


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
    """A stored thing that does not exist; ``kind`` names it (dataset, mesh, analysis, figure, ...).

    ``code`` is ``<kind>_not_found`` (``mesh_not_found``: the API's public codes) or ``not_found`` without a kind.
    """

    code = "not_found"
    http_status = 404

    def __init__(self, detail: str, kind: str | None = None):
        super().__init__(detail)
        self.kind = kind
        if kind:
            self.code = f"{kind}_not_found"


class DuplicateNameError(ScaleScopeError):
    """A name that must be unique (a dataset, an API key) is taken; ``code`` is ``duplicate_<kind>``
    (``duplicate_dataset``) or ``duplicate_name`` without a kind."""

    code = "duplicate_name"
    http_status = 409

    def __init__(self, detail: str, kind: str | None = None):
        super().__init__(detail)
        self.kind = kind
        if kind:
            self.code = f"duplicate_{kind}"
