"""The Celery app of ``workers.celery_app`` with kombu's message-loss window held open, for fault tests only.

kombu's Redis transport takes a message off its queue (BRPOP) and only then records it as unacknowledged
(``QoS.append``: ZADD + HSET of the ``unacked`` index and hash). A worker killed between the two leaves the message
in neither place, so no visibility timeout ever restores it (kombu issue #305). With
``SCALESCOPE_TEST_APPEND_DELAY=<seconds>`` this app prints ``popped, not yet recorded`` and sleeps that long in that
window, so a test can kill the worker inside it deterministically. Without the variable it is the plain app. The
production code has no such hook.
"""

from __future__ import annotations

import os
import time

from kombu.transport import redis as kombu_redis

from workers.celery_app import app  # noqa: F401  (what `celery -A` looks for)

_append = kombu_redis.QoS.append


def _slow_append(self, message, delivery_tag):
    delay = float(os.environ.get("SCALESCOPE_TEST_APPEND_DELAY") or 0)
    if delay:
        print(f"popped, not yet recorded: {message.delivery_info.get('routing_key')} {delivery_tag}", flush=True)
        time.sleep(delay)
    return _append(self, message, delivery_tag)


kombu_redis.QoS.append = _slow_append
