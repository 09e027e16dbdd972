"""API keys: the sha256 of a plaintext is stored, never the plaintext; roles and revocation.
"""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.errors import DuplicateNameError, NotFoundError
from service.storage.models import ROLES, ApiKey, utcnow


def hash_api_key(plaintext: str) -> str:
    return hashlib.sha256(plaintext.encode("utf-8")).hexdigest()


def create_api_key(session: Session, name: str, role: str = "writer") -> tuple[ApiKey, str]:
    """Create a key called ``name`` with ``role`` (reader | writer | admin); returns ``(row, plaintext)`` — the
    plaintext is never stored."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if get_api_key_by_name(session, name) is not None:
        raise DuplicateNameError(f"an API key named {name!r} already exists", kind="api_key")
    plaintext = "ss_" + secrets.token_urlsafe(32)
    row = ApiKey(name=name, key_hash=hash_api_key(plaintext), prefix=plaintext[:8], role=role)
    session.add(row)
    session.flush()
    return row, plaintext


def get_api_key_by_name(session: Session, name: str) -> ApiKey | None:
    return session.scalar(select(ApiKey).where(ApiKey.name == name))


def get_api_key_by_hash(session: Session, key_hash: str) -> ApiKey | None:
    """The key (revoked or not) whose sha256 hex is ``key_hash``, else None."""
    return session.scalar(select(ApiKey).where(ApiKey.key_hash == key_hash))


def find_active_api_key(session: Session, plaintext: str) -> ApiKey | None:
    """The non-revoked key whose hash matches ``plaintext``, else None."""
    return session.scalar(
        select(ApiKey).where(ApiKey.key_hash == hash_api_key(plaintext), ApiKey.revoked_at.is_(None))
    )


def list_api_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.id)))


def require_api_key(session: Session, name: str) -> ApiKey:
    row = get_api_key_by_name(session, name)
    if row is None:
        raise NotFoundError(f"no API key named {name!r}", kind="api_key")
    return row


def set_api_key_role(session: Session, name: str, role: str) -> ApiKey:
    """Change a key's role (its datasets stay its own; a reader owner can no longer write or share them)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    row = require_api_key(session, name)
    row.role = role
    session.flush()
    return row


def revoke_api_key(session: Session, name: str) -> ApiKey:
    row = get_api_key_by_name(session, name)
    if row is None:
        raise NotFoundError(f"no API key named {name!r}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.flush()
    return row
