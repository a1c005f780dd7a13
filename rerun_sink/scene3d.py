"""A MuJoCo scene in a Rerun recording, in 3-D: each body's geoms once as static shapes in the
body's frame, then the bodies' poses over time as ``Transform3D`` columns, batched off any
real-time path (`BodyPoses` only copies arrays; its sends happen where the caller has slack).

Entities, under ``ROOT`` (``world``; z up, metres):

* ``world/<body>/geoms``: the body's geoms (static), by type: boxes (``Boxes3D``), capsules
  (``Capsules3D``), cylinders (``Cylinders3D``) and spheres (``Ellipsoids3D``), each placed in
  the body frame with MuJoCo's ``geom_pos`` / ``geom_quat``, coloured with ``geom_rgba``;
  planes and meshes are left out (the floor would hide the scene from below; the models here
  have no meshes). The world body's geoms are logged under ``world/world/geoms``.
* ``world/<body>``: ``Transform3D`` (translation ``xpos``, quaternion ``xquat``) per sampled
  tick, on the ``tick`` timeline, relative to ``world``;
* ``world/tool_path``: ``Points3D`` of the tool tip per sampled tick (a trail in a view whose
  time range runs from the start to the cursor);
* ``world/contact_force``: ``Arrows3D`` from the tool tip along the measured external force,
  ``FORCE_SCALE`` metres per newton.

Quaternions: MuJoCo stores (w, x, y, z), Rerun takes (x, y, z, w). The module reads the
model's and data's arrays only (it imports NumPy and Rerun, not MuJoCo): posing a model from
joint positions is the caller's (``mujoco.mj_kinematics``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

ROOT = "world"
#: Arrow length per newton of contact force [m/N]: the 40 N force limit draws 0.2 m.
FORCE_SCALE = 0.005

_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 0, 2, 3, 4, 5, 6


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternions (last axis) as Rerun's (x, y, z, w)."""
    q = np.asarray(wxyz, dtype=np.float64)
    return np.concatenate((q[..., 1:], q[..., :1]), axis=-1)


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`v` rotated by the unit quaternion (w, x, y, z)."""
    w, u = float(wxyz[0]), np.asarray(wxyz[1:], dtype=np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def body_name(model: Any, body: int) -> str:
    """A body's entity name: its MuJoCo name, or ``body<id>`` for an unnamed one."""
    return model.body(body).name or f"body{body}"


def log_geoms(rec: Any, model: Any, root: str = ROOT) -> list[int]:
    """Each body's geoms as static shapes under ``root/<body>/geoms`` (see the module
    docstring); returns the ids of the bodies that have any, the world body first if it has."""
    import rerun as rr

    bodies: dict[int, dict[int, list[int]]] = {}
    for g in range(model.ngeom):
        kind = int(model.geom_type[g])
        if kind in (_BOX, _CAPSULE, _CYLINDER, _SPHERE, _ELLIPSOID):
            bodies.setdefault(int(model.geom_bodyid[g]), {}).setdefault(kind, []).append(g)
    for body, kinds in sorted(bodies.items()):
        path = f"{root}/{body_name(model, body)}/geoms"
        for kind, geoms in kinds.items():
            size = model.geom_size[geoms]
            pos, quat = model.geom_pos[geoms], model.geom_quat[geoms]
            colors = np.clip(np.round(255 * model.geom_rgba[geoms]), 0, 255).astype(np.uint8)
            if kind == _BOX:
                shape = rr.Boxes3D(
                    half_sizes=size, centers=pos, quaternions=_xyzw(quat), colors=colors,
                    fill_mode="solid",
                )  # fmt: skip
                rec.log(f"{path}/boxes", shape, static=True)
            elif kind == _CAPSULE:
                # Rerun's capsule runs from its origin along +z; MuJoCo's is centred.
                half = size[:, 1]
                start = np.array(
                    [
                        p - _rotate(q, np.array([0.0, 0.0, h]))
                        for p, q, h in zip(pos, quat, half, strict=True)
                    ]
                )
                shape = rr.Capsules3D(
                    lengths=2 * half, radii=size[:, 0], translations=start,
                    quaternions=_xyzw(quat), colors=colors,
                )  # fmt: skip
                rec.log(f"{path}/capsules", shape, static=True)
            elif kind == _CYLINDER:
                shape = rr.Cylinders3D(
                    lengths=2 * size[:, 1], radii=size[:, 0], centers=pos,
                    quaternions=_xyzw(quat), colors=colors, fill_mode="solid",
                )  # fmt: skip
                rec.log(f"{path}/cylinders", shape, static=True)
            else:
                half_sizes = np.repeat(size[:, :1], 3, axis=1) if kind == _SPHERE else size
                shape = rr.Ellipsoids3D(
                    half_sizes=half_sizes, centers=pos, quaternions=_xyzw(quat), colors=colors,
                    fill_mode="solid",
                )  # fmt: skip
                rec.log(f"{path}/ellipsoids", shape, static=True)
    # The sampled series' looks, static beside their temporal positions.
    rec.log(
        f"{root}/tool_path",
        rr.Points3D.from_fields(radii=[0.002], colors=[(148, 103, 189)]),
        static=True,
    )
    rec.log(
        f"{root}/contact_force",
        rr.Arrows3D.from_fields(radii=[0.003], colors=[(214, 39, 40)]),
        static=True,
    )
    return sorted(bodies)


@dataclass
class BodyPoses:
    """Buffers of the scene's sampled states, sent as columns: the moving bodies' poses, the
    tool tip and the contact force. `add` copies (no allocation); `send` writes what is
    buffered and empties the buffers."""

    model: Any
    capacity: int = 64
    root: str = ROOT
    bodies: list[int] = field(default_factory=list)
    timeline: str = "tick"

    def __post_init__(self) -> None:
        if not self.bodies:
            # The world body does not move: its geoms sit in the root frame.
            self.bodies = [b for b in range(1, self.model.nbody)]
        self.names = [body_name(self.model, b) for b in self.bodies]
        n, k = int(self.capacity), len(self.bodies)
        self._ticks = np.zeros(n, np.int64)
        self._pos = np.zeros((n, k, 3))
        self._quat = np.zeros((n, k, 4))
        self._tip = np.zeros((n, 3))
        self._force = np.zeros((n, 3))
        self._n = 0
        self._ids = np.asarray(self.bodies, dtype=np.intp)

    @property
    def full(self) -> bool:
        return self._n >= len(self._ticks)

    def add(self, tick: int, data: Any, tip: Any, force: Any) -> None:
        """One sample: every body's ``xpos``/``xquat`` of `data`, the tool tip [m] and the
        external force on the tool [N] (world frame). A full buffer drops the sample (the
        caller sends in time: `full`)."""
        i = self._n
        if i >= len(self._ticks):
            return
        self._ticks[i] = tick
        self._pos[i] = data.xpos[self._ids]
        self._quat[i] = data.xquat[self._ids]
        self._tip[i] = tip
        self._force[i] = force
        self._n = i + 1

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The buffered samples (ticks, positions, quaternions, tips, forces), copied, and the
        buffers emptied; None when empty."""
        n = self._n
        if n == 0:
            return None
        self._n = 0
        return (
            self._ticks[:n].copy(), self._pos[:n].copy(), self._quat[:n].copy(),
            self._tip[:n].copy(), self._force[:n].copy(),
        )  # fmt: skip

    def jobs(self, batch: tuple[np.ndarray, ...]) -> list[tuple[Any, ...]]:
        """One send per entity of `batch` (from `take`), as ``(entity, kind, ticks, *arrays)``
        with kind ``pose``, ``points`` or ``arrows``: a real-time caller sends one per slack
        (`send_job`), the others all at once (`send`)."""
        ticks, pos, quat, tip, force = batch
        index = (self.timeline, ticks)
        out: list[tuple[Any, ...]] = [
            (f"{self.root}/{name}", "pose", index, pos[:, j], quat[:, j])
            for j, name in enumerate(self.names)
        ]
        out.append((f"{self.root}/tool_path", "points", index, tip))
        out.append((f"{self.root}/contact_force", "arrows", index, tip, FORCE_SCALE * force))
        return out

    def send(self, rec: Any, batch: tuple[np.ndarray, ...] | None = None) -> int:
        """Write `batch` (default: `take`) to `rec` as columns; returns the samples sent."""
        batch = self.take() if batch is None else batch
        if batch is None:
            return 0
        for job in self.jobs(batch):
            send_job(rec, job)
        return len(batch[0])


def send_job(rec: Any, job: tuple[Any, ...]) -> None:
    """One entity's columns of `BodyPoses.jobs`: one ``send_columns`` call."""
    import rerun as rr

    entity, kind, (timeline, ticks) = job[0], job[1], job[2]
    if kind == "pose":
        columns = rr.Transform3D.columns(translation=job[3], quaternion=_xyzw(job[4]))
    elif kind == "points":
        columns = rr.Points3D.columns(positions=job[3])
    else:
        columns = rr.Arrows3D.columns(origins=job[3], vectors=job[4])
    rec.send_columns(entity, indexes=[rr.TimeColumn(timeline, sequence=ticks)], columns=columns)


def scene_view(name: str = "Robot (3-D)", timeline: str = "tick") -> Any:
    """A 3-D view of the scene for a blueprint: the bodies as of the time cursor, the tool path
    from the start of the recording up to it (on `timeline`)."""
    import rerun.blueprint as rrb

    return rrb.Spatial3DView(
        name=name,
        origin=f"/{ROOT}",
        overrides={
            f"/{ROOT}/tool_path": rrb.VisibleTimeRanges(
                rrb.VisibleTimeRange(
                    timeline,
                    start=rrb.TimeRangeBoundary.infinite(),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                )
            )
        },
    )
