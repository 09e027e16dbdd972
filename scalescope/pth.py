"""``python -m scalescope.pth``: write ``scalescope-core.pth`` into this environment's site-packages, so that the
core names (``service``, ``api``, ``cli``, ``workers``, ``migrations``) import in every process of it without
``import scalescope`` first: for an environment that is ScaleScope's alone (the server image, where ``gunicorn
api.wsgi:app``, ``celery -A workers.celery_app`` and ``alembic`` run them; the checkout's ``make install``).
The path entry is appended to ``sys.path``: another distribution's package of the same name still wins."""

from __future__ import annotations

from scalescope._layout import write_pth

if __name__ == "__main__":
    print(write_pth())
