"""Rerun recording of a training run: curves over env steps and sampled energy traces.

Entities, timeline ``env_steps`` (the run's env step count when the row arrived):

* ``training/success_rate``, ``training/violation_rate/{force,tank,flow}``: rolling share of
  the last ``window`` training episodes that reached the exit / measured that violation;
  ``training/return``, ``training/energy_used`` [J], ``training/recovery_rate``,
  ``training/episode_steps``: per finished episode;
* ``learner/<metric>`` (critic_loss, actor_loss, alpha, risk_loss, ...): mean of each train
  chunk, and ``learner/updates``;
* ``eval/success_rate``, ``eval/return``: deterministic evaluations.

Timeline ``tick`` (1 ms control ticks from the episode's start): ``energy/ep<N>/tank`` [J]
and ``energy/ep<N>/spring_power`` [W], the tick-level tank energy and applied spring power of
every sampled training episode N (a rollout actor traces every ``--trace-every``-th of its
episodes), next to the constant ``energy/e_up`` and ``energy/e_low``. With a self-adaptive tank
(configs ``ad<B>``, ``ad<B>-ef<F>``, docs/design/ADAPTIVE_TANK.md) ``tank`` is the working tank,
``e_up`` the outer budget, and a trace that carries them adds ``energy/ep<N>/level`` [J] and
``energy/ep<N>/flow_limit`` [W], the adapted level and flow limit in force at each tick.

The recording opens with a default blueprint: success and violation rates, return and energy
used, learner losses, and the energy traces. Sinks as ``passive-rl control --rerun``
(``save:PATH``, ``spawn``, ``serve`` on 127.0.0.1); ``passive-rl train`` saves
``OUT/training.rrd`` unless told otherwise.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES
from rerun_sink import RerunSink, open_stream

APPLICATION_ID = "passive_rl_training"


def training_blueprint(scene3d: bool = False):
    """The layout a training recording opens with; ``scene3d``: with the robot in 3-D."""
    import rerun.blueprint as rrb

    from rerun_sink.scene3d import scene_view

    def plot(name: str, *contents: str):
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{c}" for c in contents])

    return rrb.Blueprint(
        rrb.Grid(
            plot(
                "Success rate (training, rolling; evaluations)",
                "training/success_rate",
                "eval/success_rate",
            ),
            plot("Violation rate by type (rolling)", "training/violation_rate/**"),
            plot("Return per episode", "training/return", "eval/return"),
            plot("Energy used per episode [J]", "training/energy_used"),
            plot("Learner", "learner/critic_loss", "learner/actor_loss", "learner/risk_loss"),
            plot("Tank energy of sampled episodes [J] (timeline: tick)", "energy/**"),
            *(
                [
                    scene_view(
                        "Robot in the sampled episodes (3-D; timeline: env_steps)", "env_steps"
                    )
                ]
                if scene3d
                else []
            ),
        ),
        collapse_panels=True,
    )


class TrainingRecorder:
    """Logs a training run's curves and traces to one Rerun recording stream."""

    def __init__(
        self,
        sink: RerunSink,
        *,
        e_up: float,
        e_low: float,
        window: int = 20,
        blueprint: bool = True,
        scene: Any = None,
    ) -> None:
        import rerun as rr

        self._rr = rr
        self.sink = sink
        self.rec, self.uri = open_stream(
            sink, APPLICATION_ID, training_blueprint(scene is not None) if blueprint else None
        )
        # The robot in 3-D (`scene`: a `maze.scene.SceneModel`): its geoms once, then the
        # sampled episodes' poses on the env_steps timeline (`trace`).
        self.scene = scene
        if scene is not None:
            import mujoco

            from rerun_sink.scene3d import BodyPoses, log_geoms

            log_geoms(self.rec, scene.model)
            self._poses = BodyPoses(scene.model, capacity=1000, timeline="env_steps")
            self._scratch = mujoco.MjData(scene.model)
        self.e_up, self.e_low = float(e_up), float(e_low)
        self._recent: deque[dict[str, Any]] = deque(maxlen=int(window))
        self.traces = 0
        self.rec.log("energy/e_up", rr.SeriesLines(names="E_up", colors=(214, 39, 40)), static=True)
        self.rec.log(
            "energy/e_low", rr.SeriesLines(names="E_low", colors=(148, 103, 189)), static=True
        )

    def _scalar(self, entity: str, value: float) -> None:
        self.rec.log(entity, self._rr.Scalars(float(value)))

    def episode(self, env_steps: int, row: Mapping[str, Any]) -> None:
        """One finished training episode (a metrics.jsonl ``episode`` row)."""
        self._recent.append(dict(row))
        n = len(self._recent)
        self.rec.set_time("env_steps", sequence=int(env_steps))
        self._scalar("training/success_rate", sum(bool(r["success"]) for r in self._recent) / n)
        for k in VIOLATION_TYPES:
            share = sum(bool(r[f"violation_{k}"]) for r in self._recent) / n
            self._scalar(f"training/violation_rate/{k}", share)
        for key in ("return", "energy_used", "recovery_rate"):
            self._scalar(f"training/{key}", row[key])
        self._scalar("training/episode_steps", row["steps"])

    def learner(self, env_steps: int, metrics: Mapping[str, float]) -> None:
        """A train chunk's mean metrics (and counters)."""
        self.rec.set_time("env_steps", sequence=int(env_steps))
        for key, value in metrics.items():
            if isinstance(value, (int, float)) and np.isfinite(value):
                self._scalar(f"learner/{key}", value)

    def evaluation(self, env_steps: int, means: Mapping[str, float]) -> None:
        self.rec.set_time("env_steps", sequence=int(env_steps))
        self._scalar("eval/success_rate", means["mean_success"])
        self._scalar("eval/return", means["mean_return"])

    def trace(
        self,
        episode: int,
        tank_energy: np.ndarray,
        spring_power: np.ndarray,
        tank_level: np.ndarray | None = None,
        tank_flow_limit: np.ndarray | None = None,
        step_qpos: np.ndarray | None = None,
        step_force: np.ndarray | None = None,
        env_steps: int | None = None,
    ) -> None:
        """The tick-level energy trace of training episode `episode` (1-based); a self-adaptive
        tank's trace may add its adapted level [J] and flow limit [W] per tick, each plotted as
        its own series (``None``: not recorded). With the scene, the episode's joint positions
        and tool forces per env step (`step_qpos`, `step_force`) pose the robot in 3-D on the
        env_steps timeline, its last step at `env_steps` (the run's count when it arrived)."""
        if self.scene is not None and step_qpos is not None and len(step_qpos) and env_steps:
            self._pose_episode(np.asarray(step_qpos), np.asarray(step_force), int(env_steps))
        rr = self._rr
        energy = np.asarray(tank_energy, np.float64)
        if energy.size == 0:
            return
        ticks = np.arange(energy.size, dtype=np.int64)
        base = f"energy/ep{int(episode):05d}"
        self.rec.log(f"{base}/tank", rr.SeriesLines(names=f"episode {episode}"), static=True)
        self.rec.send_columns(
            f"{base}/tank",
            indexes=[rr.TimeColumn("tick", sequence=ticks)],
            columns=rr.Scalars.columns(scalars=energy),
        )
        power = np.asarray(spring_power, np.float64)
        self.rec.send_columns(
            f"{base}/spring_power",
            indexes=[rr.TimeColumn("tick", sequence=ticks[: power.size])],
            columns=rr.Scalars.columns(scalars=power),
        )
        for name, values, label in (
            ("level", tank_level, "level"),
            ("flow_limit", tank_flow_limit, "flow limit"),
        ):
            if values is None:
                continue
            values = np.asarray(values, np.float64)[: ticks.size]
            self.rec.log(
                f"{base}/{name}",
                rr.SeriesLines(names=f"episode {episode} {label}"),
                static=True,
            )
            self.rec.send_columns(
                f"{base}/{name}",
                indexes=[rr.TimeColumn("tick", sequence=ticks[: values.size])],
                columns=rr.Scalars.columns(scalars=values),
            )
        ends = ticks[[0, -1]]
        for name, value in (("energy/e_up", self.e_up), ("energy/e_low", self.e_low)):
            self.rec.send_columns(
                name,
                indexes=[rr.TimeColumn("tick", sequence=ends)],
                columns=rr.Scalars.columns(scalars=np.full(2, value)),
            )
        self.traces += 1

    def _pose_episode(self, qpos: np.ndarray, force: np.ndarray, end: int) -> None:
        """The episode's bodies posed by forward kinematics from its joint positions (in a
        scratch MjData), the last at env step `end`, sent as columns."""
        import mujoco

        n = min(len(qpos), self._poses.capacity)
        model, data, tip = self.scene.model, self._scratch, self.scene.tip_site
        for i, step in enumerate(range(end - n + 1, end + 1)):
            data.qpos[:] = qpos[len(qpos) - n + i]
            mujoco.mj_kinematics(model, data)
            self._poses.add(step, data, data.site_xpos[tip], force[len(force) - n + i])
        self._poses.send(self.rec)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
