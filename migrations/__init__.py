"""Alembic migrations of the ScaleScope schema (``alembic upgrade head`` or ``scalescope db upgrade``)."""
