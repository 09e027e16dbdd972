# ScaleScope image: one image for the API (gunicorn), the Celery workers and the one-shot migration.
# Build: docker compose build   (or: docker build -t scalescope .)
# No secret is baked in: every setting comes from the environment at run time (see .env.example).
#
# Reproducible: the base image is pinned to a Debian release (bookworm: SuiteSparse 5.12, libcholmod3) and every
# Python package is installed at the exact version and hash of requirements/image.lock (`make lock` refreshes it).
# The fast eigen path is built in: scikit-sparse (CHOLMOD) is compiled in the build stage against SuiteSparse's
# headers; the final image gets only the runtime libraries (libcholmod3 and what it links), no compiler.

# ---- build stage: compiler + SuiteSparse headers; the locked dependencies into a self-contained venv ----
FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential libsuitesparse-dev \
    && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# The lock first (its own layer: a code change does not reinstall the dependencies). scikit-sparse has no
# wheel: pip builds it here from its sdist (hash-checked), against /usr/include/suitesparse.
COPY requirements/image.lock ./requirements/
RUN pip install --upgrade pip \
    && pip install --require-hashes -r requirements/image.lock \
    && python -c "import sksparse.cholmod"
# Then the project itself, without resolving anything again (README.md is the package's readme).
COPY pyproject.toml README.md ./
COPY service ./service
COPY workers ./workers
COPY api ./api
COPY cli ./cli
COPY migrations ./migrations
COPY scalescope ./scalescope
# The wheel holds one top-level package (scalescope, the core under scalescope/_core); this environment is
# ScaleScope's alone, so scalescope.pth makes the core names import everywhere (gunicorn api.wsgi:app, celery -A
# workers.celery_app, alembic's migrations/env.py) without `import scalescope` first.
# -P: the installed scalescope, not /src's copy (the .pth must name the venv's core, not the sources).
RUN pip install --no-deps . \
    && python -P -m scalescope.pth \
    && python -c "from service.spectrum import cholmod_available; assert cholmod_available()"

# ---- runtime stage: the virtual environment, CHOLMOD's shared libraries, the Alembic files, a non-root user ----
FROM python:3.11-slim-bookworm AS runtime
# libcholmod3 pulls exactly what scikit-sparse's extension links (AMD, COLAMD, CAMD, CCOLAMD, METIS, BLAS/LAPACK).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libcholmod3 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 scalescope \
    && useradd --system --uid 10001 --gid scalescope --home-dir /app --shell /usr/sbin/nologin scalescope
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
# `alembic upgrade head` runs from here: alembic.ini points at ./migrations.
COPY alembic.ini ./
COPY migrations ./migrations
# gunicorn reads ./gunicorn.conf.py: the API's worker class (gthread, slow clients bounded) and timeouts
COPY gunicorn.conf.py ./
# the neighbour index folder of the compose file's `neighbors` volume (a new named volume copies this ownership)
RUN mkdir -p /var/lib/scalescope/neighbors && chown -R scalescope:scalescope /app /var/lib/scalescope
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    GUNICORN_CMD_ARGS="--bind=0.0.0.0:8000"
# Fails the build if the final image cannot load CHOLMOD (a runtime library missing from the list above).
RUN python -c "from service.spectrum import cholmod_available; assert cholmod_available(), 'CHOLMOD not loadable'"
USER scalescope
EXPOSE 8000
# The compose file chooses the command of each service; alone, the image serves the API.
CMD ["gunicorn", "api.wsgi:app"]
