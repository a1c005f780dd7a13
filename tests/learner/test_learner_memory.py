"""The allocator setting of the CPU update: `keep_freed_memory` sets glibc's mmap and trim
thresholds to the documented values, and leaves them alone where the user decides.

Each case runs in a fresh interpreter and reads the thresholds back from what glibc does with
blocks whose fate the thresholds alone decide: an explicit threshold turns glibc's dynamic one
off, the heap's free top is trimmed away first, and a block is freed only once it is the one
next to the top. Nothing here depends on how the interpreter's own allocations left the heap
(the page-fault comparison that shows what the setting buys is a benchmark: `passive-rl bench
learner`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from learner import memory

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="glibc's mallopt and chunk headers"
)

MB = 1 << 20

# Prints {"applied": ..., "mmapped": {size: bool}, "trimmed": bool}: whether a block of each
# size came from mmap (the chunk header's IS_MMAPPED bit), and whether freeing a 100 MB block at
# the heap's top gave it back to the system (glibc trims the top once it exceeds the trim
# threshold). For the second part mmap is switched off (M_MMAP_MAX 0), which changes neither
# threshold, so the 100 MB block comes from the heap whatever the mmap threshold is.
_PROBE = """
import ctypes, json, sys
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
libc.sbrk.restype = ctypes.c_void_p
libc.sbrk.argtypes = [ctypes.c_ssize_t]
libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
libc.malloc_trim.argtypes = [ctypes.c_size_t]
import importlib.util
spec = importlib.util.spec_from_file_location("memory", sys.argv[3])  # without torch's import
memory = importlib.util.module_from_spec(spec)
spec.loader.exec_module(memory)
applied = memory.keep_freed_memory() if sys.argv[1] == "on" else None
MB = 1 << 20

def size_field(p):
    return ctypes.c_size_t.from_address(p - 8).value

def mmapped(size):
    p = libc.malloc(size)
    out = bool(size_field(p) & 2)
    libc.free(p)
    return out

libc.malloc_trim(0)  # the heap's free top is gone: a block too big for the bins extends it
sizes = [int(s) for s in sys.argv[2].split(",")]
blocks = {s: mmapped(s) for s in sizes}
libc.mallopt(-4, 0)  # M_MMAP_MAX
held, trimmed = [], None
for _ in range(8):
    p = libc.malloc(100 * MB)
    end = p - 16 + (size_field(p) & ~7)  # the next chunk
    brk = libc.sbrk(0)
    if end + (ctypes.c_size_t.from_address(end + 8).value & ~7) == brk:  # it is the top
        libc.free(p)
        trimmed = libc.sbrk(0) < brk
        break
    held.append(p)
print(json.dumps({"applied": applied, "mmapped": blocks, "trimmed": trimmed}))
"""


def _probe(mode: str, sizes: tuple[int, ...], env: dict[str, str] | None = None) -> dict:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    clean.pop(memory.SWITCH, None)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode, ",".join(map(str, sizes)), memory.__file__],
        capture_output=True,
        text=True,
        check=True,
        env={**clean, **(env or {})},
        timeout=120,
    )
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["mmapped"] = {int(k): v for k, v in res["mmapped"].items()}
    assert res["trimmed"] is not None, f"no 100 MB block next to the heap's top: {res}"
    return res


def test_the_documented_thresholds_are_in_force() -> None:
    assert memory.MMAP_THRESHOLD == 32 * MB and memory.TRIM_THRESHOLD == 1024 * MB
    res = _probe("on", (40 * MB, 20 * MB, 5 * MB, 1 * MB))
    assert res["applied"] is True
    # Blocks of a group update's size (5 MB at 10 seeds, up to 20 MB) come from the heap,
    # where they are reused; above the 32 MB threshold they are still mmapped.
    assert res["mmapped"] == {40 * MB: True, 20 * MB: False, 5 * MB: False, 1 * MB: False}, res
    # 100 MB of freed top is far below the 1 GiB trim threshold: kept.
    assert res["trimmed"] is False, res


def test_glibcs_own_thresholds_trim_and_mmap_what_the_setting_keeps() -> None:
    """The same probe without the setting (explicit glibc values, so nothing dynamic): the
    comparison that shows the probe can tell the two apart."""
    env = {"MALLOC_MMAP_THRESHOLD_": str(128 << 10), "MALLOC_TRIM_THRESHOLD_": str(128 << 10)}
    res = _probe("off", (20 * MB, 5 * MB), env)
    assert res["mmapped"] == {20 * MB: True, 5 * MB: True} and res["trimmed"] is True, res


def test_a_users_own_threshold_is_left_alone() -> None:
    res = _probe("on", (5 * MB, 1 * MB), {"MALLOC_MMAP_THRESHOLD_": str(128 << 10)})
    assert res["applied"] is False
    # The user's 128 KiB mmap threshold holds (the setting would keep these in the heap), and
    # so does glibc's trim threshold (at most 64 MiB, never the setting's 1 GiB).
    assert res["mmapped"] == {5 * MB: True, 1 * MB: True} and res["trimmed"] is True, res
    res = _probe("on", (5 * MB,), {"MALLOC_TRIM_THRESHOLD_": str(128 << 10)})
    assert res["applied"] is False and res["trimmed"] is True, res


def test_the_switch_at_zero_leaves_glibcs_defaults() -> None:
    res = _probe("on", (1 * MB,), {memory.SWITCH: "0"})
    assert res["applied"] is False
    # glibc's own trim threshold is at most twice its dynamic mmap threshold's 32 MiB ceiling:
    # a 100 MB free top is given back, which the setting would have kept.
    assert res["trimmed"] is True, res
    assert _probe("on", (1 * MB,), {memory.SWITCH: " 1 "})["applied"] is True
