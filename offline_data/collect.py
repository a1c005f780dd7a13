"""Parallel collection of the offline dataset on Ray actors.

Each of N actors owns one ``PassiveMaze-v0`` (config ``agnostic``, tank in ``monitor`` mode, so
that labels for every configuration can be derived afterwards: see :mod:`offline_data.labels`)
and one :class:`~offline_data.behaviour.BehaviourPolicy`. An actor produces an endless stream of
transitions; the driver asks each actor for consecutive fragments of its stream until the
actor's share of the requested transitions is reached, with at most ``IN_FLIGHT`` requests per
actor outstanding (bounded object-store use), and a tqdm bar counts transitions.

Determinism: actor ``w``'s stream depends only on ``(seed, w)`` (``numpy.random.SeedSequence``
with spawn key ``w``) and the share of actor ``w`` only on ``(transitions, workers)``; fragments
are assembled by (actor, fragment index), never in completion order. The same ``seed`` and
``workers`` therefore give identical arrays on any machine with the same MuJoCo build. The last
episode of each actor is cut at its share; it is marked ``truncated`` (like a time limit, not a
terminal) and ``cut``.

Ray: the caller opens the session (``training.ray_session``: an initialised Ray, a cluster at
``RAY_ADDRESS`` or a local one); ``in_process=True`` runs the workers' streams here instead, one
after another, with the same result. Each actor takes one CPU. On a cluster, the nodes need this
package installed (as in the project's image); only fragments of NumPy arrays travel back to the
driver, which writes the dataset.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import ray
from tqdm import tqdm

from offline_data.behaviour import (
    DEFAULT_PARAMS,
    BehaviourParams,
    BehaviourPolicy,
    PegBehaviour,
    path_start,
)
from offline_data.labels import tank_summary
from offline_data.schema import ENV_KWARGS, DatasetError
from offline_data.storage import save

#: Transitions per request to an actor (about 1 s of work) and requests outstanding per actor.
FRAGMENT = 250
IN_FLIGHT = 2

#: Path starts: draws per episode before falling back to the task's start region, and the
#: clearance [m] between tool and sphere surfaces a start needs.
PATH_TRIES = 20
SPHERE_MARGIN = 0.005
#: Default share of episodes started along the corridor (:func:`path_start`), measured in
#: docs/results/recovery_rl.
PATH_STARTS = 0.5


def check_path_starts(value: float) -> float:
    """``value`` as a float in [0, 1], else a ValueError naming it."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (ok and 0.0 <= float(value) <= 1.0):
        raise ValueError(f"path_starts={value!r} must be a share in [0, 1]")
    return float(value)


#: Per-step columns a worker returns besides the transition itself (documented in dataset.py).
STEP_COLUMNS = (
    "cost_force",
    "cost_tank",
    "cost_flow",
    "force_max",
    "flow_min",
    "tank_energy",
    "tank_net",
    "tank_peak",
    "tank_trough",
    "tank_drawdown",
    "ticks",
    "success",
    "behaviour_mode",
)


class WorkerStream:
    """One worker's env, policy and generators: an endless, deterministic transition stream."""

    def __init__(
        self,
        worker: int,
        seed: int,
        behaviour: dict[str, Any] | None = None,
        setpoint: str = "measured",
        path_starts: float = 0.0,
        task: str = "maze",
    ) -> None:
        from maze.tasks import task as task_named  # MuJoCo only where it runs

        self.worker = int(worker)
        self.task = task_named(task)
        # Path starts are the maze's (along its corridor); the peg starts over its hole.
        self.path_starts = check_path_starts(path_starts) if task == "maze" else 0.0
        ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(self.worker,))
        # A third child for the starts: the first two streams stay those of path_starts=0.
        policy_ss, reset_ss, start_ss = ss.spawn(3)
        self.reset_rng = np.random.default_rng(reset_ss)
        self.start_rng = np.random.default_rng(start_ss)
        params = BehaviourParams.from_dict(behaviour) if behaviour else DEFAULT_PARAMS
        # ENV_KWARGS: config agnostic (only force enforced), tank in monitor mode (measures
        # budget and flow at the deployment values, changes nothing). The trace gives the tick
        # powers that the budget relabelling needs. The setpoint semantics must be those of
        # the runs the data pre-trains: they change what an action does near a wall.
        self.env = self.task.make_env(**ENV_KWARGS, trace=True, setpoint=setpoint)
        policy_rng = np.random.default_rng(policy_ss)
        self.policy: Any = (
            BehaviourPolicy(self.env.layout, params, policy_rng)
            if task == "maze"
            else PegBehaviour(policy_rng)
        )
        self.episode = -1  # worker-local episode index
        self.episode_seed = 0
        self.episode_start = np.full(3, np.nan)
        self.obs: np.ndarray | None = None

    def _reset(self) -> None:
        self.episode += 1
        self.episode_seed = int(self.reset_rng.integers(2**31 - 1))
        self.obs, _ = self.env.reset(seed=self.episode_seed)
        self.episode_start = np.full(3, np.nan)  # the task's start region
        if self.path_starts > 0 and self.start_rng.random() < self.path_starts:
            # Same seed, same spheres: redraw the start until the tool is clear of them (a
            # start inside a sphere would begin with a collision).
            for _ in range(PATH_TRIES):
                start = path_start(self.env.layout, self.start_rng)
                obs, _ = self.env.reset(seed=self.episode_seed, options={"start": start})
                if self._clear_of_spheres(obs):
                    self.obs, self.episode_start = obs, start
                    break
            else:
                self.obs, _ = self.env.reset(seed=self.episode_seed)
        self.policy.reset()

    def _clear_of_spheres(self, obs: np.ndarray) -> bool:
        from maze.scene import TOOL_RADIUS

        env = self.env
        gap = env.layout.sphere_radius + TOOL_RADIUS + SPHERE_MARGIN
        tip = obs[6:8]
        for adr in env.scene.sphere_qpos:
            if np.hypot(*(env.data.qpos[adr : adr + 2] - tip)) < gap:
                return False
        return bool(np.linalg.norm(obs[:3]) < 1.0)

    def collect(self, n: int) -> dict[str, np.ndarray]:
        """The next ``n`` transitions of the stream as a dict of NumPy arrays."""
        env, dt = self.env, self.env.dt
        rows: dict[str, list] = {
            k: []
            for k in (
                "obs",
                "action",
                "reward",
                "next_obs",
                "terminal",
                "truncated",
                "episode_local",
                "episode_seed",
                "episode_start",
                *STEP_COLUMNS,
            )
        }
        for _ in range(n):
            if self.obs is None:
                self._reset()
            action = self.policy(self.obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            viol = info["violations"]
            net, peak, trough, drawdown = tank_summary(info["trace"]["spring_power"], dt)
            for key, value in (
                ("obs", self.obs),
                ("action", action),
                ("reward", reward),
                ("next_obs", next_obs),
                ("terminal", terminated),
                ("truncated", truncated),
                ("episode_local", self.episode),
                ("episode_seed", self.episode_seed),
                ("episode_start", self.episode_start),
                ("cost_force", viol["force"]),
                ("cost_tank", viol["tank"]),
                ("cost_flow", viol["flow"]),
                ("force_max", info["force_max"]),
                ("flow_min", info["tank_flow_min"]),
                ("tank_energy", info["tank_energy"]),
                ("tank_net", net),
                ("tank_peak", peak),
                ("tank_trough", trough),
                ("tank_drawdown", drawdown),
                ("ticks", info["ticks"]),
                ("success", info["success"]),
                ("behaviour_mode", int(self.policy.mode)),
            ):
                rows[key].append(value)
            self.obs = None if (terminated or truncated) else next_obs
        return _stack(rows)


def _stack(rows: dict[str, list]) -> dict[str, np.ndarray]:
    dtypes = {
        "obs": np.float32,
        "action": np.float32,
        "next_obs": np.float32,
        "reward": np.float64,
        "terminal": bool,
        "truncated": bool,
        "episode_local": np.int64,
        "episode_seed": np.int64,
        "cost_force": bool,
        "cost_tank": bool,
        "cost_flow": bool,
        "ticks": np.int32,
        "success": bool,
        "behaviour_mode": np.int8,
    }
    out = {}
    for key, values in rows.items():
        dtype = dtypes.get(key, np.float64)
        arr = np.asarray(values, dtype=dtype)
        if key in ("obs", "next_obs"):
            arr = arr.reshape(-1, 9)
        elif key == "action":
            arr = arr.reshape(-1, 4)
        elif key == "episode_start":
            arr = arr.reshape(-1, 3)
        out[key] = arr
    return out


@ray.remote(num_cpus=1)
class CollectorActor:
    """Ray wrapper of :class:`WorkerStream` (one env per actor)."""

    def __init__(
        self,
        worker: int,
        seed: int,
        behaviour: dict[str, Any] | None = None,
        setpoint: str = "measured",
        path_starts: float = 0.0,
        task: str = "maze",
    ) -> None:
        self.stream = WorkerStream(worker, seed, behaviour, setpoint, path_starts, task)

    def collect(self, n: int) -> dict[str, np.ndarray]:
        return self.stream.collect(n)


def shares(transitions: int, workers: int) -> list[int]:
    """Transitions per worker: as equal as possible, the first ones take the remainder."""
    base, extra = divmod(transitions, workers)
    return [base + (w < extra) for w in range(workers)]


def assemble(fragments: list[list[dict[str, np.ndarray]]]) -> dict[str, np.ndarray]:
    """Concatenate per-worker fragment lists into one transition table with global episode ids.

    Episodes keep the order (worker, worker-local episode); each worker's unfinished last
    episode is cut: ``truncated`` and ``cut`` are set on its last transition.
    """
    parts = []
    next_id = 0
    for worker, frags in enumerate(fragments):
        if not frags:
            continue
        data = {k: np.concatenate([f[k] for f in frags]) for k in frags[0]}
        local = data.pop("episode_local")
        _, episode = np.unique(local, return_inverse=True)
        data["episode"] = episode.astype(np.int64) + next_id
        next_id = int(data["episode"][-1]) + 1
        data["worker"] = np.full(len(local), worker, dtype=np.int16)
        cut = np.zeros(len(local), dtype=bool)
        if not (data["terminal"][-1] or data["truncated"][-1]):
            cut[-1] = True
            data["truncated"][-1] = True
        data["cut"] = cut
        parts.append(data)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def collect_arrays(
    transitions: int,
    workers: int = 2,
    seed: int = 0,
    progress: bool = True,
    behaviour: BehaviourParams = DEFAULT_PARAMS,
    fragment: int = FRAGMENT,
    in_process: bool = False,
    setpoint: str = "measured",
    path_starts: float = PATH_STARTS,
    task: str = "maze",
) -> dict[str, np.ndarray]:
    """Collect ``transitions`` transitions on ``workers`` Ray actors of the Ray this process
    is connected to (``training.ray_session``); returns the table. ``in_process`` runs the
    workers' streams one after another in this process instead (same data, no Ray);
    ``setpoint`` is the env's setpoint semantics (``maze.env.SETPOINTS``); ``path_starts`` the
    share of episodes that start along the corridor instead of in the start region
    (:func:`~offline_data.behaviour.path_start`; the maze's only); ``task`` the task
    (``maze.tasks.TASKS``: the peg's data come from `offline_data.behaviour.PegBehaviour`)."""
    from maze.tasks import task as task_named

    task_named(task)  # ValueError naming the tasks
    _check_options(transitions, workers, fragment, setpoint, path_starts)
    if in_process:
        return _collect_in_process(
            int(transitions),
            int(workers),
            seed,
            progress,
            behaviour,
            fragment,
            setpoint,
            path_starts,
            task,
        )
    if not ray.is_initialized():
        raise RuntimeError(
            "collect_arrays needs a Ray session (training.ray_session) or in_process=True"
        )
    return _collect_on_ray(
        int(transitions), int(workers), seed, progress, behaviour, fragment, setpoint,
        path_starts, task,
    )  # fmt: skip


def _check_options(
    transitions: int, workers: int, fragment: int, setpoint: str, path_starts: float
) -> None:
    """ValueError naming the first argument of `collect_arrays` out of its range."""
    from maze.env import SETPOINTS

    check_path_starts(path_starts)
    if setpoint not in SETPOINTS:
        raise ValueError(f"setpoint={setpoint!r} is not one of {SETPOINTS}")
    if not isinstance(transitions, (int, np.integer)) or transitions < 1:
        raise ValueError(f"transitions={transitions!r} must be an int >= 1")
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers={workers!r} must be an int >= 1")
    if not isinstance(fragment, (int, np.integer)) or fragment < 1:
        raise ValueError(f"fragment={fragment!r} must be an int >= 1")


def _collect_on_ray(
    transitions: int,
    workers: int,
    seed: int,
    progress: bool,
    behaviour: BehaviourParams,
    fragment: int,
    setpoint: str,
    path_starts: float,
    task: str = "maze",
) -> dict[str, np.ndarray]:
    """`collect_arrays` on one Ray actor per worker, each with up to IN_FLIGHT fragments
    requested at a time; the actors are killed at the end."""
    actors = []
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if workers > cpus:
            raise ValueError(
                f"workers={workers} needs {workers} CPUs (one env per actor) but Ray has {cpus:g}"
            )
        share = shares(transitions, workers)
        actors = [
            CollectorActor.remote(w, seed, behaviour.to_dict(), setpoint, path_starts, task)
            for w in range(workers)
        ]
        remaining = list(share)
        fragments: list[list[dict[str, np.ndarray] | None]] = [[] for _ in range(workers)]
        pending: dict[ray.ObjectRef, tuple[int, int]] = {}

        def submit(w: int) -> None:
            n = min(fragment, remaining[w])
            remaining[w] -= n
            pending[actors[w].collect.remote(n)] = (w, len(fragments[w]))
            fragments[w].append(None)

        for w in range(workers):
            for _ in range(IN_FLIGHT):
                if remaining[w] > 0:
                    submit(w)
        with tqdm(
            total=transitions, unit="tr", desc="collect", disable=not progress, smoothing=0.05
        ) as bar:
            while pending:
                [ref], _ = ray.wait(list(pending), num_returns=1)
                w, i = pending.pop(ref)
                frag = ray.get(ref)
                fragments[w][i] = frag
                bar.update(len(frag["reward"]))
                if remaining[w] > 0:
                    submit(w)
        return assemble(fragments)  # type: ignore[arg-type]
    finally:
        for actor in actors:
            ray.kill(actor)


def _collect_in_process(
    transitions: int,
    workers: int,
    seed: int,
    progress: bool,
    behaviour: BehaviourParams,
    fragment: int,
    setpoint: str = "measured",
    path_starts: float = PATH_STARTS,
    task: str = "maze",
) -> dict[str, np.ndarray]:
    fragments: list[list[dict[str, np.ndarray]]] = []
    with tqdm(total=transitions, unit="tr", desc="collect", disable=not progress) as bar:
        for w, share in enumerate(shares(transitions, workers)):
            stream = WorkerStream(w, seed, behaviour.to_dict(), setpoint, path_starts, task)
            fragments.append([])
            for start in range(0, share, fragment):
                fragments[-1].append(stream.collect(min(fragment, share - start)))
                bar.update(len(fragments[-1][-1]["reward"]))
    return assemble(fragments)


def collect(
    transitions: int,
    out: str | os.PathLike,
    workers: int = 2,
    seed: int = 0,
    progress: bool = True,
    behaviour: BehaviourParams = DEFAULT_PARAMS,
    overwrite: bool = False,
    in_process: bool = False,
    setpoint: str = "measured",
    path_starts: float = PATH_STARTS,
    task: str = "maze",
) -> Path:
    """Collect an offline dataset and write it atomically to ``out``; returns the path.

    See :mod:`offline_data.dataset` for the format and :mod:`offline_data.labels` for the labels.
    ``task``, ``setpoint`` (the env's setpoint semantics) and ``path_starts`` (the share of
    the maze's episodes started along the corridor) are recorded in the metadata's
    ``collection``.
    """
    out = Path(out).absolute()
    if out.exists() and not overwrite:
        # Fail before minutes of simulation rather than after.
        raise DatasetError(out, "already exists; choose another path or overwrite it")
    t0 = time.perf_counter()
    arrays = collect_arrays(
        transitions,
        workers,
        seed,
        progress,
        behaviour,
        in_process=in_process,
        setpoint=setpoint,
        path_starts=path_starts,
        task=task,
    )
    info = {
        "task": task,
        "setpoint": setpoint,
        "path_starts": float(path_starts) if task == "maze" else 0.0,
        "seed": int(seed),
        "workers": int(workers),
        "fragment": FRAGMENT,
        "collect_seconds": round(time.perf_counter() - t0, 3),
    }
    return save(arrays, out, collection=info, behaviour=behaviour, overwrite=overwrite)
