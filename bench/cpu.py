"""Where the CPU goes while training runs: cores used by each role of a local Ray session.

A local session's processes all descend from the driver that started Ray: the GCS, the
raylet and its agents are the driver's children, every Ray worker the raylet's. So the CPU
seconds of that process tree (``/proc/<pid>/stat``, user and system time), taken at two
moments, tell how many cores each role kept busy in between:

* ``learner``: the learner actor (its OpenMP threads count while they spin-wait too);
* ``rollout actors``: every rollout actor;
* ``driver``: the process that runs the training loop (Ray's client threads in it too);
* ``Ray``: everything else in the tree (raylet, GCS, agents, monitors, idle workers).

On a machine with as many cores as the session uses, the shares say how much of them the
learner had; what the others took is what it could not have. Linux only (``/proc``);
elsewhere, or for a driver that joined a cluster (whose raylet is not its child), the tree
holds the driver alone, and `bench train` prints no cores for a run whose learner it does not
find in the tree.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass

ROLES = ("learner", "rollout actors", "driver", "Ray")
_ROLE_OF_WORKER = {"ray::LearnerActor": "learner", "ray::RolloutActor": "rollout actors"}


@dataclass(frozen=True)
class ProcessTime:
    """One process at one moment: when it started (tells a reused pid apart), its role and
    its CPU seconds so far."""

    started: str
    role: str
    cpu_s: float


def role_of(cmdline: str, pid: int, driver: int) -> str:
    """The role (`ROLES`) of a process of the tree from its command line: Ray names a worker
    after the actor it hosts (``ray::LearnerActor.train`` while in that method)."""
    if pid == driver:
        return "driver"
    head = cmdline.split(" ", 1)[0].split(".", 1)[0]
    return _ROLE_OF_WORKER.get(head, "Ray")


def cpu_snapshot(root: int | None = None) -> dict[int, ProcessTime]:
    """`root` (default: this process) and all its descendants: pid -> `ProcessTime`. Empty
    without ``/proc``; processes that end while it reads are left out."""
    root = os.getpid() if root is None else root
    tick = os.sysconf("SC_CLK_TCK")
    parent: dict[int, int] = {}
    seen: dict[int, tuple[str, float]] = {}
    try:
        pids = [int(e) for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                # The command name (field 2) may hold spaces; the fields after it do not.
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        parent[pid] = int(fields[1])
        seen[pid] = (fields[19], (int(fields[11]) + int(fields[12])) / tick)
    children: dict[int, list[int]] = {}
    for pid, ppid in parent.items():
        children.setdefault(ppid, []).append(pid)
    tree, stack = [], [root]
    while stack:
        pid = stack.pop()
        if pid in seen:
            tree.append(pid)
            stack.extend(children.get(pid, []))
    out = {}
    for pid in tree:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        started, cpu_s = seen[pid]
        out[pid] = ProcessTime(started, role_of(cmdline, pid, root), cpu_s)
    return out


def cores_by_role(
    before: dict[int, ProcessTime], after: dict[int, ProcessTime], wall_s: float
) -> dict[str, float]:
    """Cores each role kept busy between two snapshots `wall_s` seconds apart (every role of
    `ROLES`, 0.0 where it had no process). A process that started in between counts all its
    CPU time; one that ended in between is missing from `after` and counts nothing."""
    if wall_s <= 0:
        raise ValueError(f"wall_s={wall_s} must be > 0")
    used: Counter[str] = Counter(dict.fromkeys(ROLES, 0.0))
    for pid, now in after.items():
        then = before.get(pid)
        same = then is not None and then.started == now.started
        used[now.role] += now.cpu_s - (then.cpu_s if same else 0.0)
    return {role: used[role] / wall_s for role in ROLES}
