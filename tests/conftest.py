"""What every test shares: its own Ray.

``RAY_ADDRESS=local`` for the whole run, so that a bare ``ray.init()`` in a test (or in the code
under test) starts a Ray of its own instead of joining a cluster this machine happens to run,
or a dead one that ``/tmp/ray`` still names (a stale ``ray_current_cluster`` file makes such an
init fail). The tests of a cluster set ``RAY_ADDRESS`` to theirs.
"""

from __future__ import annotations

import os

os.environ["RAY_ADDRESS"] = "local"
