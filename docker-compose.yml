# ScaleScope for a team: PostgreSQL + Redis + a one-shot migration + the API (gunicorn) + Celery workers.
#
#   cp .env.example .env        # then set POSTGRES_PASSWORD (and anything else you want to change)
#   docker compose up -d        # builds the image, migrates the database, starts api and worker
#   docker compose up -d --scale worker=4
#   docker compose --profile monitoring up -d flower   # optional Celery monitor on 127.0.0.1:5555
#
# Every value below is read from .env or the shell (`${NAME:-default}`); the README (Deploy for a team, Configuration) has the table.
# Nothing secret is in the image: the database password and API keys only ever come from the environment.

name: scalescope

# The settings of service/config.py, identical for migrate, api and worker.
x-app-env: &app-env
  DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-scalescope}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (cp .env.example .env)}@postgres:5432/${POSTGRES_DB:-scalescope}
  CELERY_BROKER_URL: redis://redis:6379/0
  CELERY_RESULT_BACKEND: redis://redis:6379/1
  SCALESCOPE_CELERY_QUEUE: ${SCALESCOPE_CELERY_QUEUE:-scalescope}
  SCALESCOPE_K_MAX: ${SCALESCOPE_K_MAX:-150}
  SCALESCOPE_K: ${SCALESCOPE_K:-100}
  SCALESCOPE_T: ${SCALESCOPE_T:-32}
  SCALESCOPE_MAX_UPLOAD_BYTES: ${SCALESCOPE_MAX_UPLOAD_BYTES:-52428800}
  SCALESCOPE_MAX_VERTICES: ${SCALESCOPE_MAX_VERTICES:-200000}
  SCALESCOPE_SEARCH_MAX_VERTICES: ${SCALESCOPE_SEARCH_MAX_VERTICES:-20000}
  SCALESCOPE_WORKERS: ${SCALESCOPE_WORKERS:-2}
  SCALESCOPE_READ_REQUIRES_KEY: ${SCALESCOPE_READ_REQUIRES_KEY:-false}
  SCALESCOPE_API_KEYS: ${SCALESCOPE_API_KEYS:-}
  SCALESCOPE_UPLOAD_RATE_PER_MINUTE: ${SCALESCOPE_UPLOAD_RATE_PER_MINUTE:-600}
  SCALESCOPE_READ_RATE_PER_MINUTE: ${SCALESCOPE_READ_RATE_PER_MINUTE:-6000}
  SCALESCOPE_NEIGHBORS_CACHE_BYTES: ${SCALESCOPE_NEIGHBORS_CACHE_BYTES:-2147483648}
  # on the `neighbors` volume (api): a restart or an upgrade keeps the index files instead of rebuilding them
  SCALESCOPE_NEIGHBORS_CACHE_DIR: ${SCALESCOPE_NEIGHBORS_CACHE_DIR:-/var/lib/scalescope/neighbors}
  SCALESCOPE_NEIGHBORS_RECONCILE_SECONDS: ${SCALESCOPE_NEIGHBORS_RECONCILE_SECONDS:-60}
  SCALESCOPE_NEIGHBORS_BATCH_THREADS: ${SCALESCOPE_NEIGHBORS_BATCH_THREADS:-2}
  SCALESCOPE_LOG_LEVEL: ${SCALESCOPE_LOG_LEVEL:-INFO}
  SCALESCOPE_TASK_TIME_LIMIT: ${SCALESCOPE_TASK_TIME_LIMIT:-3600}
  SCALESCOPE_DISTRIBUTED_MIN_SHAPES: ${SCALESCOPE_DISTRIBUTED_MIN_SHAPES:-1000}
  SCALESCOPE_MAX_ATTEMPTS: ${SCALESCOPE_MAX_ATTEMPTS:-3}
  # recovery: every worker runs the reconciler (README, Operations: recovery); nothing else to deploy
  SCALESCOPE_LEASE_SECONDS: ${SCALESCOPE_LEASE_SECONDS:-60}
  SCALESCOPE_RECONCILE_SECONDS: ${SCALESCOPE_RECONCILE_SECONDS:-10}
  SCALESCOPE_FAMILIES: ${SCALESCOPE_FAMILIES:-true}
  SCALESCOPE_READ_TIMEOUT: ${SCALESCOPE_READ_TIMEOUT:-10}
  SCALESCOPE_MIN_BODY_RATE: ${SCALESCOPE_MIN_BODY_RATE:-65536}
  SCALESCOPE_MAX_JSON_BYTES: ${SCALESCOPE_MAX_JSON_BYTES:-65536}
  SCALESCOPE_MAX_JSON_DEPTH: ${SCALESCOPE_MAX_JSON_DEPTH:-32}
  SCALESCOPE_MAX_NPZ_UNCOMPRESSED_BYTES: ${SCALESCOPE_MAX_NPZ_UNCOMPRESSED_BYTES:-1073741824}
  SCALESCOPE_VIEW_CACHE_BYTES: ${SCALESCOPE_VIEW_CACHE_BYTES:-268435456}
  SCALESCOPE_AUTH_FAILURES_PER_MINUTE: ${SCALESCOPE_AUTH_FAILURES_PER_MINUTE:-30}
  # One BLAS thread per process: parallelism comes from worker processes, and threaded BLAS makes the
  # small eigenproblems of this workload much slower.
  OPENBLAS_NUM_THREADS: "1"
  OMP_NUM_THREADS: "1"
  MKL_NUM_THREADS: "1"

# One image for migrate, api and worker (built once from the Dockerfile, `pip install .` from pyproject.toml).
x-app: &app
  image: ${SCALESCOPE_IMAGE:-scalescope:latest}
  build:
    context: .
    dockerfile: Dockerfile
  environment: *app-env

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-scalescope}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (cp .env.example .env)}
      POSTGRES_DB: ${POSTGRES_DB:-scalescope}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$${POSTGRES_USER}\" -d \"$${POSTGRES_DB}\""]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 10s

  redis:
    image: redis:7
    restart: unless-stopped
    # Append-only file: queued tasks survive a Redis restart.
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 12

  # Builds or upgrades the schema, then exits; api and worker start only after it succeeded.
  migrate:
    <<: *app
    command: ["alembic", "upgrade", "head"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *app
    command: ["gunicorn", "api.wsgi:app"]
    init: true
    restart: unless-stopped
    environment:
      <<: *app-env
      # gunicorn reads gunicorn.conf.py (in the image's /app: the worker class and slow-client bounds), then these
      # options (the test runs the same command with a loopback bind).
      GUNICORN_CMD_ARGS: --bind=0.0.0.0:8000 --workers=${SCALESCOPE_API_WORKERS:-2} --timeout=120 --access-logfile=-
    volumes:
      - neighbors:/var/lib/scalescope/neighbors
    ports:
      - "${SCALESCOPE_API_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 20s
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

  # Scale with `docker compose up -d --scale worker=N`: no container_name and no host port, so N copies can run.
  # It consumes all three queues (meshes, analyses, query blocks: celery without -Q). Dedicated workers on a subset:
  #   docker compose run -d --name analysis-worker worker scalescope worker --queues analysis,blocks -c 1
  worker:
    <<: *app
    command: ["celery", "-A", "workers.celery_app", "worker", "--loglevel=${SCALESCOPE_LOG_LEVEL:-INFO}", "--concurrency=${SCALESCOPE_WORKERS:-2}"]
    init: true
    restart: unless-stopped
    # Time for a running mesh to finish on `docker compose stop` (unfinished tasks are re-queued: acks_late).
    stop_grace_period: 60s
    healthcheck:
      # Ping only this container's own node (celery@<hostname>), so one dead worker is reported as unhealthy.
      test: ["CMD-SHELL", "celery -A workers.celery_app inspect ping --destination celery@$$HOSTNAME --timeout 10"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 30s
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully

  # Optional Celery monitor: `docker compose --profile monitoring up -d`; published on the host's loopback only
  # (reach it from elsewhere through an SSH tunnel), since Flower has no authentication by default.
  flower:
    image: mher/flower:2.0
    profiles: ["monitoring"]
    restart: unless-stopped
    command: ["celery", "flower", "--port=5555"]
    environment:
      CELERY_BROKER_URL: redis://redis:6379/0
    ports:
      - "127.0.0.1:${FLOWER_PORT:-5555}:5555"
    depends_on:
      redis:
        condition: service_healthy

volumes:
  pgdata:
  redisdata:
  neighbors:
