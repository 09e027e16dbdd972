# ScaleScope image: one image for the API (gunicorn), the Celery workers and the one-shot migration.
# Build: docker compose build   (or: docker build -t scalescope .)
# No secret is baked in: every setting comes from the environment at run time (see .env.example).

# ---- build stage: install the project from pyproject.toml into a self-contained virtual environment ----
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Only what the package build needs (README.md is the package's readme in pyproject.toml).
COPY pyproject.toml README.md ./
COPY service ./service
COPY workers ./workers
COPY api ./api
COPY migrations ./migrations
# The runtime dependencies only: the dev extra (pytest, hypothesis, ...) never enters the image.
RUN pip install --upgrade pip && pip install .

# ---- runtime stage: the virtual environment, the Alembic files, a non-root user ----
FROM python:3.11-slim AS runtime
# Every dependency installs from a manylinux wheel: no compiler and no build tools in the final image.
RUN groupadd --system --gid 10001 scalescope \
    && useradd --system --uid 10001 --gid scalescope --home-dir /app --shell /usr/sbin/nologin scalescope
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
# `alembic upgrade head` runs from here: alembic.ini points at ./migrations.
COPY alembic.ini ./
COPY migrations ./migrations
RUN chown -R scalescope:scalescope /app
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    GUNICORN_CMD_ARGS="--bind=0.0.0.0:8000"
USER scalescope
EXPOSE 8000
# The compose file chooses the command of each service; alone, the image serves the API.
CMD ["gunicorn", "api.wsgi:app"]
