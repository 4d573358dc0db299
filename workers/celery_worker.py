"""A module-level Celery app from the environment, for the ``celery`` command (``-A workers.celery_worker``).

``tomoseg worker`` is the usual way to start a worker; this module serves health checks such as
``celery -A workers.celery_worker inspect ping -d cpu@$HOSTNAME``.
"""

from __future__ import annotations

from workers.celery_app import make_celery
from workers.settings import Settings

app = make_celery(Settings())
