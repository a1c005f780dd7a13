"""Rerun recording of the control process's energy traces, batched off the 1 kHz path.

The tick loop only writes a few floats into preallocated arrays (:meth:`EnergyRecorder.record`).
Every ``chunk`` ticks the arrays are sealed into send jobs (one per entity); the loop runs at
most one job per tick, and only in the slack before the next tick's deadline
(:meth:`EnergyRecorder.pump`), each job one ``send_columns`` call (about 0.2 ms). A bounded
backlog drops the oldest jobs (counted) rather than grow. :meth:`close` sends what is left.

Entities (timeline ``tick``, one row per 1 ms control tick unless noted):

* ``tank/energy`` [J], ``tank/flow`` [W], ``tank/flow_limit`` [W] (Edot_low; first and last
  tick of each chunk), ``filter/alpha``, ``stiffness/k1``, ``stiffness/k2`` [N/m] (applied),
  ``wrench/force`` [N] (|f| at the F/T sensor), ``wrench/force_limit`` [N];
* ``tool/path``: ``Points2D`` of the tool tip (world x, y [m]) every ``path_every`` ticks;
* ``episode/index`` (scalar at each episode start) and ``events`` (``TextLog``: episode start
  and end with its outcome).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

SCALARS = ("tank/energy", "tank/flow", "filter/alpha", "stiffness/k1", "stiffness/k2",
           "wrench/force")


def parse_sink(spec: str | None) -> Path | None:
    """``save:PATH`` -> Path; None -> None. Other sinks are not implemented yet."""
    if spec is None:
        return None
    kind, _, rest = spec.partition(":")
    if kind != "save" or not rest:
        raise ValueError(f"--rerun {spec!r}: expected save:PATH (e.g. save:run.rrd)")
    return Path(rest)


class EnergyRecorder:
    """Batches per-tick traces into ``rr.send_columns`` calls on an explicit RecordingStream."""

    def __init__(self, path: str | Path, *, flow_limit: float, force_limit: float,
                 chunk: int = 250, path_every: int = 10, max_jobs: int = 2000,
                 application_id: str = "passive_rl_control") -> None:
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self.flow_limit, self.force_limit = float(flow_limit), float(force_limit)
        self.chunk, self.path_every, self.max_jobs = int(chunk), int(path_every), int(max_jobs)
        self._ticks = np.zeros(self.chunk, np.int64)
        self._vals = np.zeros((len(SCALARS), self.chunk))
        self._n = 0
        self._path_ticks: list[int] = []
        self._path_xy: list[tuple[float, float]] = []
        self.jobs: deque = deque()
        self.sent = 0
        self.dropped = 0
        # The first send_columns of a kind costs tens of ms: pay it now, not in the loop.
        for name in ("tank/flow_limit", "wrench/force_limit"):
            value = self.flow_limit if name == "tank/flow_limit" else self.force_limit
            self._send(("scalars", name, np.array([0], np.int64), np.array([value])))
        self.rec.set_time("tick", sequence=0)
        self.rec.log("events", rr.TextLog("control process started"))

    def record(self, tick: int, energy: float, flow: float, alpha: float, k1: float, k2: float,
               force: float, xy) -> None:
        """One tick's values (cheap: array stores only)."""
        i = self._n
        self._ticks[i] = tick
        v = self._vals
        v[0, i] = energy
        v[1, i] = flow
        v[2, i] = alpha
        v[3, i] = k1
        v[4, i] = k2
        v[5, i] = force
        self._n = i + 1
        if tick % self.path_every == 0:
            self._path_ticks.append(tick)
            self._path_xy.append((float(xy[0]), float(xy[1])))
        if self._n == self.chunk:
            self.seal()

    def marker(self, tick: int, text: str, episode: int | None = None) -> None:
        """An episode marker (text event, and the episode index at an episode start)."""
        self._push(("text", "events", tick, text))
        if episode is not None:
            self._push(("scalars", "episode/index", np.array([tick], np.int64),
                        np.array([float(episode)])))

    def seal(self) -> None:
        """Turn the buffered ticks into send jobs."""
        n = self._n
        if n:
            ticks = self._ticks[:n].copy()
            for name, vals in zip(SCALARS, self._vals[:, :n].copy(), strict=True):
                self._push(("scalars", name, ticks, vals))
            ends = ticks[[0, -1]]
            self._push(("scalars", "tank/flow_limit", ends, np.full(2, self.flow_limit)))
            self._push(("scalars", "wrench/force_limit", ends, np.full(2, self.force_limit)))
            self._n = 0
        if self._path_ticks:
            self._push(("points", "tool/path", np.array(self._path_ticks, np.int64),
                        np.array(self._path_xy)))
            self._path_ticks, self._path_xy = [], []

    def _push(self, job) -> None:
        self.jobs.append(job)
        while len(self.jobs) > self.max_jobs:
            self.jobs.popleft()
            self.dropped += 1

    def pump(self, max_jobs: int = 1) -> int:
        """Send up to ``max_jobs`` pending jobs; returns how many were sent."""
        k = 0
        while self.jobs and k < max_jobs:
            self._send(self.jobs.popleft())
            k += 1
        return k

    def _send(self, job) -> None:
        rr = self._rr
        kind, entity = job[0], job[1]
        if kind == "text":
            self.rec.set_time("tick", sequence=int(job[2]))
            self.rec.log(entity, rr.TextLog(job[3]))
        elif kind == "points":
            self.rec.send_columns(entity, indexes=[rr.TimeColumn("tick", sequence=job[2])],
                                  columns=rr.Points2D.columns(positions=job[3]))
        else:
            self.rec.send_columns(entity, indexes=[rr.TimeColumn("tick", sequence=job[2])],
                                  columns=rr.Scalars.columns(scalars=job[3]))
        self.sent += 1

    def close(self) -> None:
        """Send everything left, flush the file and close the sink."""
        self.seal()
        self.pump(max_jobs=len(self.jobs))
        self.rec.flush()
        self.rec.disconnect()


def read_entities(path: str | Path) -> dict[str, int]:
    """Entity path -> number of rows in a recording (via ``rerun.chunk.RrdReader``)."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def read_scalars(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, values) of a scalar entity of a recording, sorted by tick."""
    from rerun.chunk import RrdReader

    entity = "/" + entity.strip("/")
    ticks, values = [], []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ticks.extend(batch.column(names.index("tick")).to_pylist())
        col = batch.column(next(i for i, n in enumerate(names) if n.endswith("Scalars:scalars")))
        values.extend(float(np.asarray(v).reshape(-1)[0]) for v in col.to_pylist())
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], np.asarray(values)[order]
