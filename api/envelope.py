"""The largest body of an upload request: ``SCALESCOPE_MAX_UPLOAD_BYTES`` per file plus the multipart envelope."""

from __future__ import annotations

from service.config import Settings

# Room for the multipart envelope (boundaries, part headers, the label field) around one file at the limit.
MULTIPART_OVERHEAD = 64 * 1024


def upload_body_bytes(settings: Settings) -> int:
    """The body limit of an upload endpoint (Flask's ``MAX_CONTENT_LENGTH``; api.limits answers 413 beyond)."""
    return settings.max_upload_bytes + MULTIPART_OVERHEAD
