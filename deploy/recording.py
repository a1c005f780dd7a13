"""Rerun recording of the control process's energy traces, batched off the 1 kHz path.

The tick loop only writes a few floats into preallocated arrays (:meth:`EnergyRecorder.record`).
Every ``chunk`` ticks the arrays are sealed into send jobs (one per entity); the loop runs at
most one job per tick, and only in the slack before the next tick's deadline
(:meth:`EnergyRecorder.pump`), each job one ``send_columns`` call (about 0.2 ms). A bounded
backlog drops the oldest jobs (counted) rather than grow. :meth:`close` sends what is left.

Entities (timeline ``tick``, one row per 1 ms control tick unless noted):

* ``tank/energy`` [J] with its bounds ``tank/energy_up`` (E_up) and ``tank/energy_low``
  (E_low), ``tank/flow`` [W], ``tank/flow_limit`` [W] (Edot_low), ``filter/alpha``,
  ``stiffness/k1``, ``stiffness/k2`` [N/m] (applied), ``wrench/force`` [N] (|f| at the F/T
  sensor), ``wrench/force_limit`` [N]; limits are written at the first and last tick of each
  chunk (a flat line in the plots);
* with a self-adaptive tank (``adaptive=True``: configs ``ad<B>``, ``ad<B>-ef<F>``,
  docs/design/ADAPTIVE_TANK.md), ``tank/energy`` is the working tank and ``tank/energy_up``,
  ``tank/flow_limit`` are the outer budget and flow bound; :data:`ADAPTIVE_SCALARS` add, per
  tick, the adapted level ``tank/level`` [J] and flow limit ``tank/flow_limit_adapted`` [W] in
  force, and ``tank/budget`` [J], the energy left of the budget (working tank plus reserve);
* ``tool/path``: ``Points2D`` of the tool tip (world x, y [m]) every ``path_every`` ticks;
* ``maze`` and ``tool``: static ``Transform3D`` (:data:`TOP_VIEW`, for the 2-D view);
* ``maze/walls`` (static ``Boxes2D``: the wall boxes of ``maze.scene.MazeLayout().walls()``,
  world x, y [m]), ``maze/start`` (static box) and ``maze/goal`` (static point);
* with ``scene`` (the env's ``mujoco.MjModel``), the robot in 3-D (`rerun_sink.scene3d`):
  ``world/<body>/geoms`` (static shapes), ``world/<body>`` (``Transform3D`` of each body every
  ``pose_every`` ticks, 20 by default: 50 Hz), ``world/tool_path`` (``Points3D``) and
  ``world/contact_force`` (``Arrows3D``), sampled by the caller (:meth:`record_pose`) and sent
  with the chunks like the scalars;
* ``episode/index`` (scalar at each episode start) and ``events`` (``TextLog``: episode start
  and end with its outcome).

Each scalar entity gets a static ``SeriesLines`` (name, colour). The recording carries a
default blueprint (:func:`default_blueprint`): five plots on the left (tank energy with E_up
and E_low, tank flow with its limit, alpha, stiffness k1/k2, force with its limit), the top
view of the maze with the tool path (all ticks up to the time cursor) and the episode log on
the right, with the robot in 3-D above them where the recorder has the scene. A
self-adaptive tank's recording has six plots: the working tank with the level and
E_low, the budget left with E_up, and the tank flow with the adapted and the outer flow limit
in place of the first two. The top view shows the maze from above with the robot base at the
bottom (world +x up the screen, +y to the left): static ``Transform3D`` on ``maze`` and
``tool`` (:data:`TOP_VIEW`) map the logged world x, y into Rerun's 2-D (right, down) frame.

Sinks (``--rerun``): ``save:PATH``, ``spawn[:PORT]``, ``serve[:PORT]`` (127.0.0.1 only), parsed
and opened by :mod:`rerun_sink`; its names are importable from here too.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

# The sink names, defined below both recorders (re-exported: they were defined here).
from rerun_sink import DEFAULT_VIEWER_PORT as DEFAULT_VIEWER_PORT
from rerun_sink import LOOPBACK as LOOPBACK
from rerun_sink import RerunSink
from rerun_sink import open_stream as open_stream
from rerun_sink import parse_sink as parse_sink

if TYPE_CHECKING:
    from rerun_sink.scene3d import BodyPoses

SCALARS = (
    "tank/energy",
    "tank/flow",
    "filter/alpha",
    "stiffness/k1",
    "stiffness/k2",
    "wrench/force",
)
#: Per-tick scalars of a self-adaptive tank, after SCALARS: the adapted level and flow limit in
#: force and the energy left of the outer budget.
ADAPTIVE_SCALARS = ("tank/level", "tank/flow_limit_adapted", "tank/budget")
#: Constant limit lines, written at both ends of each chunk.
LIMITS = ("tank/energy_up", "tank/energy_low", "tank/flow_limit", "wrench/force_limit")

#: (legend name, RGB) of each scalar entity.
_STYLE = {
    "tank/energy": ("energy [J]", (31, 119, 180)),
    "tank/energy_up": ("E_up", (214, 39, 40)),
    "tank/energy_low": ("E_low", (148, 103, 189)),
    "tank/flow": ("flow [W]", (44, 160, 44)),
    "tank/flow_limit": ("Edot_low", (214, 39, 40)),
    "filter/alpha": ("alpha", (255, 127, 14)),
    "stiffness/k1": ("k1 [N/m]", (31, 119, 180)),
    "stiffness/k2": ("k2 [N/m]", (255, 127, 14)),
    "wrench/force": ("|f| [N]", (23, 190, 207)),
    "wrench/force_limit": ("force limit", (214, 39, 40)),
    "episode/index": ("episode", (127, 127, 127)),
}
#: (legend name, RGB) of the self-adaptive tank's scalar entities.
_ADAPTIVE_STYLE = {
    "tank/level": ("level [J]", (255, 127, 14)),
    "tank/flow_limit_adapted": ("adapted flow limit [W]", (255, 127, 14)),
    "tank/budget": ("budget left [J]", (31, 119, 180)),
}

#: World x, y -> the 2-D view's (right, down): seen from above with the robot base at the
#: bottom, world +x up the screen and +y to the left (a static Transform3D on /maze, /tool).
TOP_VIEW = ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def default_blueprint(adaptive: bool = False, scene3d: bool = False):
    """The layout a recording opens with (see the module docstring); ``adaptive``: with the
    self-adaptive tank's series; ``scene3d``: with the robot in 3-D above the top view."""
    import rerun.blueprint as rrb

    from maze.scene import MazeLayout

    whole_run = rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
    )

    def plot(name: str, *entities: str):
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=[f"+ /{e}" for e in entities],
            axis_x=rrb.TimeAxis(view_range=whole_run),
        )

    lay = MazeLayout()
    (cx, cy), mx, my = lay.center, lay.half_x + 0.04, lay.half_y + 0.03

    if adaptive:
        tank = (
            plot("Working tank [J]", "tank/energy", "tank/level", "tank/energy_low"),
            plot("Budget left [J]", "tank/budget", "tank/energy_up"),
            plot("Tank flow [W]", "tank/flow", "tank/flow_limit_adapted", "tank/flow_limit"),
        )
    else:
        tank = (
            plot("Tank energy [J]", "tank/energy", "tank/energy_up", "tank/energy_low"),
            plot("Tank flow [W]", "tank/flow", "tank/flow_limit"),
        )
    plots = rrb.Vertical(
        *tank,
        plot("Filter alpha", "filter/alpha"),
        plot("Stiffness [N/m]", "stiffness/k1", "stiffness/k2"),
        plot("Force [N]", "wrench/force", "wrench/force_limit"),
    )
    top = rrb.Spatial2DView(
        name="Tool path over the maze (from above; robot base below, +x up, +y left)",
        origin="/",
        contents=["+ /maze/**", "+ /tool/path"],
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-cy - my, -cy + my], y_range=[-cx - mx, -cx + mx]
        ),
        time_ranges=rrb.VisibleTimeRange(
            "tick",
            start=rrb.TimeRangeBoundary.infinite(),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        ),
    )
    events = rrb.TextLogView(name="Episodes", origin="/events")
    if scene3d:
        from rerun_sink.scene3d import scene_view

        right = rrb.Vertical(scene_view(), top, events, row_shares=[4, 3, 1])
    else:
        right = rrb.Vertical(top, events, row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(plots, right, column_shares=[3, 2]), collapse_panels=True)


def log_maze(rec, layout=None) -> None:
    """The maze as static 2-D geometry in world x, y: ``maze/walls``, ``maze/start``,
    ``maze/goal``."""
    import rerun as rr

    from maze.scene import MazeLayout

    lay = layout or MazeLayout()
    for parent in ("maze", "tool"):
        rec.log(parent, rr.Transform3D(mat3x3=TOP_VIEW), static=True)
    walls = lay.walls()
    centers = np.array([lay.to_world(np.array(c)) for _, c, _ in walls])
    rec.log(
        "maze/walls",
        rr.Boxes2D(
            centers=centers,
            half_sizes=[h for _, _, h in walls],
            labels=[n for n, _, _ in walls],
            colors=(77, 140, 89),
            show_labels=False,
        ),
        static=True,
    )
    x0, x1, y0, y1 = lay.start_box
    rec.log(
        "maze/start",
        rr.Boxes2D(
            centers=[lay.to_world(np.array([(x0 + x1) / 2, (y0 + y1) / 2]))],
            half_sizes=[((x1 - x0) / 2, (y1 - y0) / 2)],
            labels=["start"],
            colors=(51, 102, 230),
        ),
        static=True,
    )
    rec.log(
        "maze/goal",
        rr.Points2D([lay.to_world(lay.goal)], radii=0.008, labels=["goal"], colors=(230, 51, 51)),
        static=True,
    )


class EnergyRecorder:
    """Batches per-tick traces into ``rr.send_columns`` calls on an explicit RecordingStream.

    ``adaptive``: a self-adaptive tank's recording, whose :meth:`record` calls also give the
    adapted level, flow limit and budget left (:data:`ADAPTIVE_SCALARS`)."""

    def __init__(
        self,
        sink: str | Path | RerunSink,
        *,
        flow_limit: float,
        force_limit: float,
        e_up: float = 6.0,
        e_low: float = 0.0,
        chunk: int = 250,
        path_every: int = 10,
        max_jobs: int = 2000,
        application_id: str = "passive_rl_control",
        blueprint: bool = True,
        adaptive: bool = False,
        scene: Any = None,
        pose_every: int = 20,
        maze: bool = True,
    ) -> None:
        import rerun as rr

        self._rr = rr
        if not isinstance(sink, RerunSink):
            sink = RerunSink("save", path=Path(sink))
        self.sink = sink
        self.path = sink.path
        self.uri: str | None = None
        self.adaptive = bool(adaptive)
        self.scalars = SCALARS + ADAPTIVE_SCALARS if self.adaptive else SCALARS
        self.rec, self.uri = open_stream(
            sink,
            application_id,
            default_blueprint(self.adaptive, scene is not None) if blueprint else None,
        )
        self.flow_limit, self.force_limit = float(flow_limit), float(force_limit)
        self.limits = {
            "tank/energy_up": float(e_up),
            "tank/energy_low": float(e_low),
            "tank/flow_limit": self.flow_limit,
            "wrench/force_limit": self.force_limit,
        }
        self.chunk, self.path_every, self.max_jobs = int(chunk), int(path_every), int(max_jobs)
        self._ticks = np.zeros(self.chunk, np.int64)
        self._vals = np.full((len(self.scalars), self.chunk), np.nan)
        self._n = 0
        self._path_ticks: list[int] = []
        self._path_xy: list[tuple[float, float]] = []
        self.jobs: deque = deque()
        self.sent = 0
        self.dropped = 0
        styles = {**_STYLE, **_ADAPTIVE_STYLE} if self.adaptive else _STYLE
        for name, (label, color) in styles.items():
            self.rec.log(name, rr.SeriesLines(names=label, colors=color), static=True)
        if maze:  # the maze's walls under the top view (another task has the 3-D view)
            log_maze(self.rec)
        # The robot in 3-D: the scene's geoms once, then body poses every pose_every ticks.
        self.pose_every = int(pose_every)
        self._wrench = np.zeros(6)
        self.poses: BodyPoses | None = None
        if scene is not None:
            from rerun_sink.scene3d import BodyPoses, log_geoms

            log_geoms(self.rec, scene)
            self.poses = BodyPoses(scene, capacity=max(1, self.chunk // self.pose_every + 1))
        # The first send_columns of a kind costs tens of ms: pay it now, not in the loop.
        for name, value in self.limits.items():
            self._send(("scalars", name, np.array([0], np.int64), np.array([value])))
        self.rec.set_time("tick", sequence=0)
        self.rec.log("events", rr.TextLog("control process started"))

    def record(
        self,
        tick: int,
        energy: float,
        flow: float,
        alpha: float,
        k1: float,
        k2: float,
        force: float,
        xy,
        level: float = math.nan,
        flow_limit: float = math.nan,
        budget: float = math.nan,
    ) -> None:
        """One tick's values (cheap: array stores only); a self-adaptive tank's recording also
        takes the adapted ``level`` [J] and ``flow_limit`` [W] in force and the ``budget`` left
        [J] (ignored otherwise)."""
        i = self._n
        self._ticks[i] = tick
        v = self._vals
        v[0, i] = energy
        v[1, i] = flow
        v[2, i] = alpha
        v[3, i] = k1
        v[4, i] = k2
        v[5, i] = force
        if self.adaptive:
            v[6, i] = level
            v[7, i] = flow_limit
            v[8, i] = budget
        self._n = i + 1
        if tick % self.path_every == 0:
            self._path_ticks.append(tick)
            self._path_xy.append((float(xy[0]), float(xy[1])))
        if self._n == self.chunk:
            self.seal()

    def record_pose(self, tick: int, data: Any, tip: Any, force: Any) -> None:
        """The scene's state at `tick` for the 3-D view (a recorder made with ``scene``; the
        caller samples every `pose_every` ticks): copies of the bodies' poses in `data`
        (``mujoco.MjData``), the tool tip [m] and the external force on the tool [N]."""
        if self.poses is not None:
            if self.poses.full:
                self._push_poses()
            self.poses.add(tick, data, tip, force)

    def sample_scene(self, tick: int, env: Any) -> None:
        """Every `pose_every` ticks, `record_pose` from a task env: its bodies, tool tip and
        measured external force (into one buffer; nothing without the scene)."""
        if self.poses is None or tick % self.pose_every:
            return
        tip = env.data.site_xpos[env.scene.tip_site]
        self.record_pose(tick, env.data, tip, env.external_wrench(self._wrench)[:3])

    def _push_poses(self) -> None:
        """The buffered poses as send jobs, one per entity (each one ``send_columns``)."""
        assert self.poses is not None
        batch = self.poses.take()
        if batch is not None:
            for job in self.poses.jobs(batch):
                self._push(("scene", job))

    def marker(self, tick: int, text: str, episode: int | None = None) -> None:
        """An episode marker (text event, and the episode index at an episode start)."""
        self._push(("text", "events", tick, text))
        if episode is not None:
            self._push(
                ("scalars", "episode/index", np.array([tick], np.int64), np.array([float(episode)]))
            )

    def seal(self) -> None:
        """Turn the buffered ticks into send jobs."""
        n = self._n
        if n:
            ticks = self._ticks[:n].copy()
            for name, vals in zip(self.scalars, self._vals[:, :n].copy(), strict=True):
                self._push(("scalars", name, ticks, vals))
            ends = ticks[[0, -1]]
            for name, value in self.limits.items():
                self._push(("scalars", name, ends, np.full(2, value)))
            self._n = 0
        if self._path_ticks:
            self._push(
                (
                    "points",
                    "tool/path",
                    np.array(self._path_ticks, np.int64),
                    np.array(self._path_xy),
                )
            )
            self._path_ticks, self._path_xy = [], []
        if self.poses is not None:
            self._push_poses()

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
        if kind == "scene":
            from rerun_sink.scene3d import send_job

            send_job(self.rec, entity)
        elif kind == "text":
            self.rec.set_time("tick", sequence=int(job[2]))
            self.rec.log(entity, rr.TextLog(job[3]))
        elif kind == "points":
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn("tick", sequence=job[2])],
                columns=rr.Points2D.columns(positions=job[3]),
            )
        else:
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn("tick", sequence=job[2])],
                columns=rr.Scalars.columns(scalars=job[3]),
            )
        self.sent += 1

    def close(self) -> None:
        """Send everything left, flush the file and close the sink."""
        self.seal()
        self.pump(max_jobs=len(self.jobs))
        self.rec.flush()
        self.rec.disconnect()


def read_entities(path: str | Path, static: bool = False) -> dict[str, int]:
    """Entity path -> number of temporal rows (``static=True``: of static rows) in the
    recording store of an .rrd (via ``rerun.chunk.RrdReader``; the blueprint is not read)."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static != static:
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def read_blueprint(path: str | Path) -> dict[str, int]:
    """Entity path -> rows of the blueprint store of an .rrd ({} if it has none)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    rows: dict[str, int] = {}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def read_views(path: str | Path) -> list[tuple[str, str, str]]:
    """(class, name, origin) of every view in the blueprint of an .rrd ([] without one): e.g.
    ``("3D", "Robot (3-D)", "/world")``."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    views = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            if chunk.entity_path.count("/") != 2 or not chunk.entity_path.startswith("/view/"):
                continue
            batch = chunk.to_record_batch()
            cols = {
                n: batch.column(i).to_pylist()
                for i, n in enumerate(batch.schema.names)
                if n.startswith("ViewBlueprint:")
            }
            if "ViewBlueprint:class_identifier" not in cols:
                continue
            for row in range(batch.num_rows):
                views.append(
                    tuple(
                        str(v[0])
                        if (v := cols.get(f"ViewBlueprint:{k}", [None] * (row + 1))[row])
                        else ""
                        for k in ("class_identifier", "display_name", "space_origin")
                    )
                )
    return views


def read_scalars(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, values) of a scalar entity of a recording, sorted by tick."""
    from rerun.chunk import RrdReader

    entity = "/" + entity.strip("/")
    ticks, values = [], []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ticks.extend(batch.column(names.index("tick")).to_pylist())
        col = batch.column(next(i for i, n in enumerate(names) if n.endswith("Scalars:scalars")))
        values.extend(float(np.asarray(v).reshape(-1)[0]) for v in col.to_pylist())
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], np.asarray(values)[order]


def read_column(path: str | Path, entity: str, component: str) -> tuple[np.ndarray, list[Any]]:
    """(ticks, values) of one component of a temporal entity (e.g. ``world/link7``,
    ``Transform3D:translation``), sorted by tick; each value as the recording holds it (a list
    of the row's instances). For a static entity the ticks are empty and the values its rows."""
    from rerun.chunk import RrdReader

    entity = "/" + entity.strip("/")
    ticks: list[int] = []
    values: list[Any] = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if component not in names:
            continue
        if not chunk.is_static:
            ticks.extend(batch.column(names.index("tick")).to_pylist())
        values.extend(batch.column(names.index(component)).to_pylist())
    if not ticks:
        return np.zeros(0, np.int64), values
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], [values[i] for i in order]
