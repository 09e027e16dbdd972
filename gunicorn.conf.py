"""gunicorn's configuration of the ScaleScope API (read from the working directory by ``gunicorn api.wsgi:app``).

The compose file and the image run gunicorn from the directory holding this file; their ``GUNICORN_CMD_ARGS``
and command-line options (``--bind``, ``--workers``, ``--threads``) override the values here.

Slow clients: the worker is gthread (``api.server.GuardedThreadWorker``): a connection only occupies a thread
once its first bytes arrive, and then for a bounded time only (``SCALESCOPE_READ_TIMEOUT`` seconds per read and
for the request line and headers, ``SCALESCOPE_MIN_BODY_RATE`` bytes per second for a body). 16 threads per
worker keep serving other requests while slow or oversized requests are being refused: CPU-bound work is
limited by the GIL, not by the thread count, so threads that wait on sockets cost little.
"""

import os

wsgi_app = "api.wsgi:app"
bind = os.environ.get("SCALESCOPE_API_BIND", "127.0.0.1:8000")  # compose: --bind=0.0.0.0:8000
worker_class = "api.server.GuardedThreadWorker"
workers = 2
threads = 16
# connections per worker at once (kept-alive ones included); beyond, the worker stops accepting for a moment
worker_connections = 256
# seconds a worker may miss its heartbeat before the arbiter restarts it (gthread's main loop beats while
# requests run in threads: this is not a request time limit)
timeout = 120
graceful_timeout = 30
# seconds an idle kept-alive connection stays open
keepalive = 5
# the request line and header sizes gunicorn accepts (its defaults, stated: 400/431 beyond)
limit_request_line = 4094
limit_request_fields = 100
limit_request_field_size = 8190
accesslog = None  # the app writes one JSON access line per request (api/request_log.py)
