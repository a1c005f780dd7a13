"""The allocator setting of the CPU update: freed multi-MB blocks are reused, not refaulted."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

# An update's pattern in small: four 5 MB tensors (the size of a 10-seed group's twin-critic
# activation) live at once and are freed, 50 times over; counts the page faults of the
# rounds after five warm-up rounds.
_PROBE = """
import json, resource, sys
import torch
from learner.memory import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "on" else None
def one_round():
    alive = []
    for _ in range(4):
        t = torch.empty(20, 256, 256)
        t.fill_(1.0)
        alive.append(t)
    del alive
for _ in range(5):
    one_round()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    one_round()
after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"applied": applied, "faults": after - before}))
"""


def _probe(mode: str, env: dict[str, str] | None = None) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **(env or {})},
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_update_sized_blocks_are_reused_without_page_faults() -> None:
    pages = 20 * 256 * 256 * 4 // 4096  # one tensor's pages
    on = _probe("on")
    assert on["applied"] is True
    # The rounds reuse the blocks: a few rounds may still fault while the heap settles
    # around the interpreter's own allocations, not all 50.
    assert on["faults"] < 10 * pages, on
    # The setting is what makes the difference: without it glibc trims the freed blocks
    # back to the system and the rounds fault them in again.
    off = _probe("off")
    assert off["faults"] > 25 * pages, off


def test_a_users_own_threshold_or_the_switch_leaves_glibc_alone() -> None:
    assert _probe("on", {"MALLOC_MMAP_THRESHOLD_": "131072"})["applied"] is False
    off = _probe("on", {"PASSIVE_RL_KEEP_FREED_MEMORY": "0"})
    assert off["applied"] is False
    pages = 20 * 256 * 256 * 4 // 4096
    assert off["faults"] > 25 * pages, off
