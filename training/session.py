"""`ray_session()`: the one way every command starts or joins Ray.

* Ray already initialised in this process (a test, a notebook, a ``ray job``): used as it is
  and left running.
* ``RAY_ADDRESS`` set: joins that cluster, and disconnects at the end.
* Otherwise: starts a local Ray on this machine's cores (or ``num_cpus``) without the
  dashboard, and shuts it down at the end.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass(frozen=True)
class RaySession:
    """What `ray_session` opened: whether it started Ray, and the cluster's resources."""

    started: bool
    cpus: int
    gpus: int


@contextmanager
def ray_session(num_cpus: int | None = None) -> Iterator[RaySession]:
    import ray

    started = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False)
        started = True
    try:
        res = ray.cluster_resources()
        yield RaySession(started, int(res.get("CPU", 0)), int(res.get("GPU", 0)))
    finally:
        if started:
            ray.shutdown()
