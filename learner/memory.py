"""Keep the CPU update's freed activations in the process instead of handing them back.

An update of S stacked seeds allocates a dozen activations and gradients of several MB
(twin critics' hidden layer, S = 10: 20 x 256 x 256 floats = 5 MB) and frees them a few
operations later. glibc serves blocks that large with mmap and unmaps them on free, or trims
the heap's freed top back to the system, so the next step's allocation of the same size
faults every page in again and the kernel zeroes it: measured on a 2-core CPU this cost a
10-seed group about a tenth of its update (`passive-rl bench learner`). Raising glibc's mmap
and trim thresholds keeps such blocks in the heap, where the next step reuses them; the
process then holds its peak heap instead of shrinking after each step, a few tens of MB.
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt parameters (glibc malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks below this come from the heap: glibc's ceiling for it on 64-bit systems.
MMAP_THRESHOLD = 32 << 20
# Freed heap top kept before trimming: far above what an update ever frees at once.
TRIM_THRESHOLD = 1 << 30
# A user's own settings of the same thresholds win.
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
#: Set to 0 to leave glibc's defaults (for a side-by-side measurement, or a tight memory cap).
SWITCH = "PASSIVE_RL_KEEP_FREED_MEMORY"

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Set the thresholds, once per process; True when this set them.

    False, and nothing changes, off glibc (no `mallopt`), where the environment sets either
    threshold itself (glibc has then applied the user's values) or sets `SWITCH` to 0.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply() -> bool:
    if not sys.platform.startswith("linux") or any(k in os.environ for k in _USER_SETTINGS):
        return False
    if os.environ.get(SWITCH, "1").strip() == "0":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 for a value it refuses.
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
