"""``passive-rl train``: distributed Recovery RL training on the maze (actors + one learner).

Driver loop (one process, talks to Ray):

* N rollout actors (`actors.rollout.RolloutActor`) each have at most ONE outstanding
  ``collect(fragment)`` request, so the object store never grows without bound.
* A fragment that arrives is counted (only arrived fragments count: a collect lost to a dead
  actor is simply re-issued) and its reference goes to the learner (`learner.actor`), which
  pulls the data itself; the driver reads only the episode statistics.
* Samples per insert: after ``--warmup`` env steps the learner owes
  ``floor((env_steps - warmup) * updates_per_step)`` updates. Updates run in chunks while the
  actors collect; an actor gets its next request only while the learner is at most one round
  of fragments behind, so the ratio holds whatever the number of actors, and the final count is
  exact.
* After each chunk the learner publishes its weights (one ``ray.put`` per version); every actor
  gets the reference once per version and fetches the object itself.
* Metrics: ``OUT/metrics.jsonl``, one JSON line per finished episode (``kind: episode``) and per
  evaluation (``kind: eval``); the same curves, learner losses and sampled tick-level energy
  traces go to a Rerun recording (`services.train_recording`, ``--rerun``).
  Checkpoint: ``OUT/checkpoint`` (learner.save_checkpoint format plus ``task_replay.npz`` /
  ``risk_replay.npz``), replaced atomically, at the end and every ``--checkpoint-every``
  updates. Before a checkpoint the driver waits for the fragments in
  flight, so the checkpoint also holds every rollout actor's stream position
  (``actors.npz``: counters, RNG streams, the running episode's actions). ``--resume OUT``
  continues counters, buffers, weights and, with the same ``--actors``, each actor's stream
  exactly where it stopped, the running episodes included.

* ``--pretrain-data DIR``: before online training the learner pre-trains the safety critic and
  the recovery policy on an offline dataset's labels for ``--config`` (SAFE_RL.md).
* Fault tolerance: rollout actors restart (Ray ``max_restarts``); a request lost with an actor
  is dropped and re-issued, a restarted actor (noticed by its failed request or by a fragment
  acting with older weights than it was sent) gets the weights again. The learner does not
  restart: a run that loses it stops, and ``--resume`` continues from the last checkpoint.

Ray: an already initialised Ray is used as is; else ``RAY_ADDRESS`` selects a cluster; else a
local Ray on all cores of this machine starts (and stops at the end).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

CHECKPOINT_DIR = "checkpoint"
METRICS_FILE = "metrics.jsonl"
REPLAY_FILES = {"task_replay": "task_replay.npz", "risk_replay": "risk_replay.npz"}
#: Rollout actors' stream positions (`RolloutActor.get_state`), keys "<actor>.<key>".
ACTORS_FILE = "actors.npz"
#: Largest number of updates in one learner call (about 0.5 s on a CPU core).
TRAIN_CHUNK = 25


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="distributed Recovery RL training (Ray actors + learner)")
    p.add_argument(
        "--config",
        default="agnostic",
        help="experiment: agnostic, eb<B>, eb<B>-ef<F> (default: agnostic)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of agent and actors (default: 0)")
    p.add_argument("--actors", type=int, default=1, help="rollout actors (default: 1)")
    p.add_argument(
        "--env-steps",
        type=int,
        default=10_000,
        help="total environment steps, over all actors (default: 10000)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="run directory (default: runs/<config>-s<seed>, or --resume's DIR)",
    )
    p.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the run in DIR (its checkpoint, buffers and counters)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_training_options(p)
    p.set_defaults(func=run)


def add_training_options(p: argparse.ArgumentParser) -> None:
    """The options that shape one training run (everything but which run it is: config, seed,
    actors, env steps, out, resume); `passive-rl sweep` takes the same ones for its trials."""
    p.add_argument(
        "--updates-per-step",
        type=float,
        default=1.0,
        help="learner updates per env step after warmup (default: 1.0)",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=500,
        help="env steps collected before the first update (default: 500)",
    )
    p.add_argument(
        "--fragment", type=int, default=50, help="env steps per collect request (default: 50)"
    )
    p.add_argument(
        "--eval-every", type=int, default=0, help="evaluate every U updates (0: never, default)"
    )
    p.add_argument(
        "--eval-episodes", type=int, default=3, help="episodes per evaluation (default: 3)"
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="also checkpoint every N updates (0: only at the end, default)",
    )
    p.add_argument(
        "--tank-mode",
        default="monitor",
        choices=["off", "monitor", "filter"],
        help="tank mode of the training env (default: monitor)",
    )
    p.add_argument(
        "--max-steps", type=int, default=200, help="episode time limit in env steps (default: 200)"
    )
    p.add_argument(
        "--reward",
        default="progress",
        choices=["progress", "distance"],
        help="reward form: progress (400 per metre gained, default) or distance (the paper's "
        "-400 per metre to go, per step; with termination on violations it teaches SAC to end "
        "episodes on a wall)",
    )
    p.add_argument(
        "--random-warmup", type=int, default=1000,
        help="first env steps (over all actors) taken with uniform random actions (default: "
        "1000)",
    )
    p.add_argument(
        "--risk-state",
        default="wrench",
        choices=["wrench", "wrench+position"],
        help="what safety critic and recovery policy see (default: wrench, as in the paper)",
    )
    p.add_argument(
        "--eps-risk", type=float, default=0.65,
        help="risk above which the recovery policy acts (default: 0.65)",
    )
    p.add_argument(
        "--violation-fraction", type=float, default=0.3,
        help="share of violations in each safety-critic batch (oversampling; default 0.3, the "
        "reference; 0 samples the replay uniformly)",
    )
    p.add_argument(
        "--no-recovery", action="store_true",
        help="plain SAC: never hand over to the recovery policy (ablation)",
    )
    p.add_argument(
        "--pretrain-data",
        default=None,
        metavar="DIR",
        help="offline dataset to pre-train safety critic and recovery policy on (its labels for "
        "--config) before online training; 'auto' (the default with Recovery RL) collects one "
        "into OUT/offline first (reused when there), 'none' skips pre-training (the default "
        "with --no-recovery and --resume)",
    )
    p.add_argument(
        "--rerun",
        default=None,
        metavar="SINK",
        help="Rerun recording of the training curves and sampled energy traces: save:PATH, "
        "spawn[:PORT], serve[:PORT] (127.0.0.1) or none (default: save:OUT/training.rrd; "
        "a resumed run writes OUT/training.resume<K>.rrd)",
    )
    p.add_argument(
        "--trace-every",
        type=int,
        default=50,
        help="each rollout actor records the tick-level tank energy of every N-th episode for "
        "the recording (0: none; default 50)",
    )
    p.add_argument(
        "--pretrain-transitions", type=int, default=40_000,
        help="transitions to collect for --pretrain-data auto (default: 40000, the paper's)",
    )
    p.add_argument(
        "--pretrain-updates",
        type=int,
        default=10_000,
        help="risk-only updates of the pre-training (default: 10000, the reference)",
    )


# -- validation ------------------------------------------------------------------------------


def _validate(args: argparse.Namespace) -> dict[str, Any]:
    """Check every argument before any work; returns parsed pieces. Raises ValueError."""
    from maze.config import ExperimentConfig
    from passivity import TankMode

    exp = ExperimentConfig.parse(args.config)  # the env's own message for unknown names
    TankMode.parse(args.tank_mode)
    checks = [
        (args.actors >= 1, f"--actors={args.actors} must be >= 1"),
        (args.env_steps >= 1, f"--env-steps={args.env_steps} must be >= 1"),
        (args.warmup >= 0, f"--warmup={args.warmup} must be >= 0"),
        (args.fragment >= 1, f"--fragment={args.fragment} must be >= 1"),
        (args.eval_every >= 0, f"--eval-every={args.eval_every} must be >= 0"),
        (args.eval_episodes >= 1, f"--eval-episodes={args.eval_episodes} must be >= 1"),
        (args.checkpoint_every >= 0, f"--checkpoint-every={args.checkpoint_every} must be >= 0"),
        (args.max_steps >= 1, f"--max-steps={args.max_steps} must be >= 1"),
        (
            math.isfinite(args.updates_per_step) and args.updates_per_step > 0,
            f"--updates-per-step={args.updates_per_step} must be a finite number > 0",
        ),
        (args.seed >= 0, f"--seed={args.seed} must be >= 0"),
        (args.random_warmup >= 0, f"--random-warmup={args.random_warmup} must be >= 0"),
        (0 < args.eps_risk < 1, f"--eps-risk={args.eps_risk} must be in (0, 1)"),
        (
            0 <= args.violation_fraction < 1,
            f"--violation-fraction={args.violation_fraction} must be in [0, 1)",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)

    if args.pretrain_updates < 1:
        raise ValueError(f"--pretrain-updates={args.pretrain_updates} must be >= 1")
    if args.trace_every < 0:
        raise ValueError(f"--trace-every={args.trace_every} must be >= 0")
    if args.pretrain_data not in (None, "none") and args.resume is not None:
        raise ValueError(
            "--pretrain-data cannot be combined with --resume (the resumed "
            "agent was already trained)"
        )
    if args.pretrain_data not in (None, "none") and args.no_recovery:
        raise ValueError(
            "--pretrain-data with --no-recovery: plain SAC never uses the safety critic the "
            "pre-training trains"
        )
    pretrain_data = args.pretrain_data
    if pretrain_data is None:  # the paper's pipeline for Recovery RL, nothing otherwise
        pretrain_data = "none" if args.no_recovery or args.resume is not None else "auto"
    if args.pretrain_transitions < 1:
        raise ValueError(f"--pretrain-transitions={args.pretrain_transitions} must be >= 1")

    resume = None
    if args.resume is not None:
        resume = _read_resume(Path(args.resume), exp.name)
        out = Path(args.out) if args.out else Path(args.resume)
        done = resume["counters"]["env_steps"]
        if args.env_steps <= done:
            raise ValueError(
                f"--env-steps={args.env_steps} is not more than the {done} env steps the run in "
                f"{args.resume} already has (--env-steps is the total)"
            )
    else:
        out = Path(args.out) if args.out else Path("runs") / f"{exp.name}-s{args.seed}"
        if (out / CHECKPOINT_DIR).exists():
            raise ValueError(
                f"{out} already holds a run ({out / CHECKPOINT_DIR}); "
                "use --resume to continue it or another --out"
            )
    from deploy.recording import RerunSink, parse_sink

    if args.rerun == "none":
        sink = None
    elif args.rerun is None:
        name = f"training.resume{resume['counters'].get('resumes', 0) + 1}.rrd" if resume else (
            "training.rrd"
        )
        sink = RerunSink("save", path=out / name)
    else:
        sink = parse_sink(args.rerun)
    pretrain = None
    collect_into = None
    if pretrain_data == "auto":
        # The paper's pipeline: collect the offline violation data first (reused if the run
        # directory already has it; collected by `run`, after the checks that need Ray).
        data = out / "offline"
        if data.exists():
            pretrain = _read_pretrain(str(data), exp)
        else:
            collect_into = data
    elif pretrain_data != "none":
        pretrain = _read_pretrain(pretrain_data, exp)
    return {
        "experiment": exp, "out": out, "resume": resume, "pretrain": pretrain, "rerun": sink,
        "collect_into": collect_into,
    }


def _read_pretrain(path: str, exp: Any) -> dict[str, Any]:
    """Risk records of `exp` from an offline dataset (its own labels; actions normalised)."""
    from offline_data.dataset import load
    from services.pretrain import risk_records

    data = load(path).for_config(exp)  # DatasetError is a ValueError
    records = risk_records(data)
    n_viol = int(np.count_nonzero(records["cost"] > 0))
    if n_viol == 0:
        raise ValueError(f"--pretrain-data {path} has no violations under config {exp.name!r}")
    return {
        "records": records,
        "path": str(path),
        "transitions": len(records["cost"]),
        "violations": n_viol,
    }


def _read_resume(run_dir: Path, config_name: str) -> dict[str, Any]:
    ckpt = run_dir / CHECKPOINT_DIR
    meta_path = ckpt / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"--resume {run_dir}: no checkpoint ({meta_path} is missing)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        run_meta, counters = meta["extra"]["run"], meta["extra"]["counters"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--resume {run_dir}: unreadable checkpoint metadata: {e}") from e
    if run_meta.get("env_config") != config_name:
        raise ValueError(
            f"--resume {run_dir}: the run was trained with --config "
            f"{run_meta.get('env_config')!r}, not {config_name!r}"
        )
    for f in REPLAY_FILES.values():
        if not (ckpt / f).is_file():
            raise ValueError(f"--resume {run_dir}: replay file {ckpt / f} is missing")
    return {"dir": ckpt, "meta": meta, "run": run_meta, "counters": counters}


# -- checkpoint ------------------------------------------------------------------------------


def save_run_checkpoint(
    out: Path,
    state: dict[str, Any],
    extra: dict[str, Any],
    actor_states: list[dict[str, np.ndarray] | None] | None = None,
) -> Path:
    """Agent checkpoint + replay .npz files (+ the actors' states, where every actor gave one)
    in OUT/checkpoint, replaced atomically."""
    from learner import Agent, AgentConfig, save_checkpoint

    cfg = AgentConfig.from_dict({**state["config"], "device": "cpu"})
    agent = Agent(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a CUDA learner's RNG state cannot move to CPU
        agent.load_state_dict(state["agent"])
    out.mkdir(parents=True, exist_ok=True)
    final = out / CHECKPOINT_DIR
    staging = Path(tempfile.mkdtemp(prefix=f".{CHECKPOINT_DIR}.tmp-", dir=out))
    try:
        ckpt = save_checkpoint(staging / "ckpt", agent, extra_meta=extra)
        arrays = {name: state[key] for key, name in REPLAY_FILES.items()}
        if actor_states and all(a is not None for a in actor_states):
            arrays[ACTORS_FILE] = {
                f"{i}.{k}": v for i, a in enumerate(actor_states) for k, v in a.items()
            }
        for name, data in arrays.items():
            with open(ckpt / name, "wb") as f:
                np.savez(f, **data)
                f.flush()
                os.fsync(f.fileno())
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{CHECKPOINT_DIR}.old-", dir=out))
            os.replace(final, old / "ckpt")
            os.replace(ckpt, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(ckpt, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def load_actor_states(ckpt: Path, n_actors: int) -> list[dict[str, np.ndarray]] | None:
    """The rollout actors' states of a run checkpoint, when it holds `n_actors` of them."""
    path = ckpt / ACTORS_FILE
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        flat = {k: z[k] for k in z.files}
    states: dict[int, dict[str, np.ndarray]] = {}
    for key, v in flat.items():
        i, _, name = key.partition(".")
        states.setdefault(int(i), {})[name] = v
    if sorted(states) != list(range(n_actors)):
        return None
    return [states[i] for i in range(n_actors)]


def load_replays(ckpt: Path) -> dict[str, dict[str, Any]]:
    """The replay state dicts saved next to a run checkpoint (no pickle)."""
    out = {}
    for key, name in REPLAY_FILES.items():
        with np.load(ckpt / name, allow_pickle=False) as z:
            out[key] = {k: z[k] for k in z.files}
    return out


# -- the run ---------------------------------------------------------------------------------


def _init_ray() -> bool:
    """Returns True when this call started Ray (and so must shut it down)."""
    import ray

    if ray.is_initialized():
        return False
    address = os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address)
    else:
        ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False)
    return True


def _jsonable(v: Any) -> Any:
    if hasattr(v, "item"):
        return v.item()
    return v


class _Stats:
    """Running episode counts of the run (restored on resume)."""

    def __init__(self, counters: dict[str, Any] | None = None) -> None:
        c = counters or {}
        self.episodes = int(c.get("episodes", 0))
        self.successes = int(c.get("successes", 0))
        self.violations = dict(c.get("violations", {"force": 0, "tank": 0, "flow": 0}))
        self.terminal_violations = int(c.get("terminal_violations", 0))

    def add(self, ep: dict[str, Any]) -> None:
        self.episodes += 1
        self.successes += int(ep["success"])
        self.terminal_violations += int(ep["violation"])
        for k in self.violations:
            self.violations[k] += int(ep[f"violation_{k}"])

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "successes": self.successes,
            "violations": dict(self.violations),
            "terminal_violations": self.terminal_violations,
        }


def run(args: argparse.Namespace, driver_cls: type | None = None) -> int:
    """The ``train`` command; driver_cls replaces the driver loop class (tests inject faults)."""
    v = _validate(args)  # before Ray, torch or MuJoCo start
    exp, out, resume, pretrain = v["experiment"], v["out"], v["resume"], v["pretrain"]

    import ray
    from tqdm import tqdm

    from actors.rollout import EPISODE_FIELDS, remote_rollout_actor
    from learner.actor import remote_learner_actor
    from services.agents import env_spaces_meta, maze_agent_config

    started = _init_ray()
    learner: Any = None
    actors: list[Any] = []
    recorder: Any = None
    try:
        res = ray.cluster_resources()
        cpus, gpus = int(res.get("CPU", 0)), int(res.get("GPU", 0))
        if args.actors > cpus:
            raise ValueError(
                f"--actors={args.actors} is more than the {cpus} CPU(s) Ray offers "
                "(one CPU per rollout actor)"
            )
        out.mkdir(parents=True, exist_ok=True)
        if v["collect_into"] is not None:
            from offline_data.collect import collect

            data = v["collect_into"]
            print(
                f"collecting {args.pretrain_transitions} offline transitions into {data} "
                "(for the pre-training; --pretrain-data none skips it)",
                file=sys.stderr,
            )
            collect(args.pretrain_transitions, data, workers=max(1, min(2, cpus)),
                    seed=args.seed, progress=not args.no_progress)  # fmt: skip
            pretrain = _read_pretrain(str(data), exp)
        if resume:
            # A resumed run keeps its own settings: the agent's config from the checkpoint and
            # the env settings from the run metadata (flags given again are not applied).
            from learner import AgentConfig

            agent_cfg = AgentConfig.from_dict(resume["meta"]["config"])
            for key in ("reward", "tank_mode", "max_steps"):
                if key in resume["run"]:
                    setattr(args, key, resume["run"][key])
        else:
            agent_cfg = maze_agent_config(
                seed=args.seed, risk_state=args.risk_state, eps_risk=args.eps_risk,
                violation_fraction=args.violation_fraction, use_recovery=not args.no_recovery,
            )
        spare = cpus - args.actors
        Learner = remote_learner_actor(num_cpus=min(1, spare), num_gpus=1 if gpus else 0)
        learner = Learner.remote(agent_cfg.to_dict(), None, max(1, min(spare, 4)))

        counters = resume["counters"] if resume else {}
        start_steps = int(counters.get("env_steps", 0))
        stats = _Stats(counters)
        resumes = int(counters.get("resumes", -1)) + 1
        if resume:
            from learner import load_checkpoint

            agent, _ = load_checkpoint(resume["dir"], expected_config=agent_cfg, device="cpu")
            replays = load_replays(resume["dir"])
            ray.get(
                learner.load_state.remote(
                    agent.state_dict(), replays["task_replay"], replays["risk_replay"], start_steps
                )
            )
            del agent, replays

        pretrain_meta = None
        if pretrain:
            t_pre = time.perf_counter()
            m = ray.get(learner.pretrain.remote(pretrain["records"], args.pretrain_updates))
            pretrain_meta = {
                "data": pretrain["path"],
                "transitions": pretrain["transitions"],
                "violations": pretrain["violations"],
                "updates": args.pretrain_updates,
                "risk_loss": m["risk_loss"],
                "seconds": round(time.perf_counter() - t_pre, 2),
            }
            print(
                f"pretrained safety critic + recovery on {pretrain['transitions']} offline "
                f"transitions ({pretrain['violations']} violations): {args.pretrain_updates} "
                f"updates, risk loss {m['risk_loss']:.4f}, {pretrain_meta['seconds']} s",
                file=sys.stderr,
            )
            del pretrain

        Rollout = remote_rollout_actor(num_cpus=1)

        def make_actors(seed: int, random_steps: int) -> list[Any]:
            return [
                Rollout.remote(
                    agent_cfg.to_dict(),
                    exp.name,
                    seed,
                    i,
                    args.tank_mode,
                    args.max_steps,
                    reward=args.reward,
                    random_steps=random_steps,
                    trace_every=args.trace_every if v["rerun"] is not None else 0,
                )
                for i in range(args.actors)
            ]

        warm_steps = -(-args.random_warmup // args.actors)
        actor_states = load_actor_states(resume["dir"], args.actors) if resume else None
        if actor_states is not None:
            # Same seeds, then each actor replays to where it stopped: the streams continue.
            actors = make_actors(args.seed, warm_steps)
            try:
                replayed = ray.get(
                    [a.set_state.remote(st) for a, st in zip(actors, actor_states, strict=True)]
                )
                print(
                    f"resume: {args.actors} rollout actor stream(s) continue exactly "
                    f"({sum(replayed)} steps of running episodes replayed)",
                    file=sys.stderr,
                )
            except ray.exceptions.RayTaskError as e:
                print(f"resume: actor states not usable ({e.cause})", file=sys.stderr)
                for a in actors:
                    ray.kill(a)
                actor_states = None
        if actor_states is None:
            if resume:
                print(
                    "resume: the actors start fresh streams (no usable actor states for "
                    f"--actors={args.actors}); their running episodes are not continued",
                    file=sys.stderr,
                )
            # A resumed run without states draws fresh streams (seed shifted by resumes).
            actors = make_actors(
                args.seed + 1_000_003 * resumes, 0 if resume else warm_steps
            )
        run_meta = {
            "env_config": exp.name,
            "experiment": exp.to_dict(),
            "seed": args.seed,
            "actors": args.actors,
            "fragment": args.fragment,
            "updates_per_step": args.updates_per_step,
            "warmup": args.warmup,
            "tank_mode": args.tank_mode,
            "max_steps": args.max_steps,
            "reward": args.reward,
            "pretrain": pretrain_meta
            if pretrain_meta is not None
            else (resume["run"].get("pretrain") if resume else None),
        }
        driver = (driver_cls or _Driver)(
            args, learner, actors, start_steps, stats, out, EPISODE_FIELDS
        )
        if v["rerun"] is not None:
            from services.train_recording import TrainingRecorder

            recorder = TrainingRecorder(v["rerun"], e_up=exp.tank.e_up, e_low=exp.tank.e_low)
            driver.recorder = recorder
            if recorder.uri:
                print(f"training recording: {recorder.uri}", file=sys.stderr)
        t0 = time.perf_counter()
        bar = tqdm(
            total=args.env_steps,
            initial=start_steps,
            unit="step",
            file=sys.stderr,
            disable=args.no_progress,
            dynamic_ncols=True,
            desc=f"train {exp.name}",
        )

        def checkpoint() -> None:
            actor_states = driver.quiesce()  # every fragment in flight arrives first
            state = ray.get(learner.state.remote())
            extra = {
                "run": run_meta,
                "counters": {
                    "env_steps": driver.env_steps,
                    "updates": driver.updates,
                    "fragments": driver.fragments,
                    "resumes": resumes,
                    "actor_failures": driver.failures,
                    "actor_restarts": driver.restarts,
                    "steps_per_actor": driver.steps_per_actor,
                    **stats.to_dict(),
                },
                "env": env_spaces_meta(),
                "replay_files": REPLAY_FILES,
            }
            save_run_checkpoint(out, state, extra, actor_states)

        driver.checkpoint = checkpoint
        interrupted = False
        # SIGTERM (docker stop, a cluster's preemption) stops the run like Ctrl-C does: the
        # driver checkpoints what it has, and --resume continues from there.
        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
        try:
            with open(out / METRICS_FILE, "a", encoding="utf-8") as metrics_file:
                driver.metrics_file = metrics_file
                driver.bar = bar
                try:
                    driver.loop()
                except KeyboardInterrupt:
                    interrupted = True
                bar.close()
                wall = time.perf_counter() - t0
                checkpoint()
        finally:
            if main_thread:
                signal.signal(signal.SIGTERM, previous)
        if interrupted:
            print(f"train {exp.name} seed {args.seed}: interrupted at {driver.env_steps} env "
                  f"steps, {driver.updates} updates; checkpoint {out / CHECKPOINT_DIR} "
                  f"(continue with --resume {out})", file=sys.stderr)
            return 130
        new_steps = driver.env_steps - start_steps
        new_updates = driver.updates - driver.start_updates
        print(
            f"train {exp.name} seed {args.seed}: {driver.env_steps} env steps, "
            f"{driver.updates} updates, {stats.episodes} episodes, {stats.successes} successes, "
            f"violations {stats.violations} in {wall:.1f} s "
            f"({new_steps / wall:.1f} env steps/s, {new_updates / wall:.1f} updates/s, "
            f"{args.actors} actors); checkpoint {out / CHECKPOINT_DIR}"
        )
        return 0
    finally:
        if recorder is not None:
            recorder.close()
        if started:
            ray.shutdown()
        else:  # a Ray we did not start: free the CPUs our actors hold
            for handle in [*actors, learner]:
                if handle is not None:
                    ray.kill(handle)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


class _Driver:
    """The collection / training loop; see the module docstring."""

    def __init__(self, args, learner, actors, start_steps, stats, out, episode_fields) -> None:
        import ray

        self.ray = ray
        self.args = args
        self.learner = learner
        self.actors: list[Any | None] = list(actors)
        self.env_steps = start_steps  # steps that ARRIVED
        self.target = args.env_steps
        self.stats = stats
        self.out = out
        self.fields = episode_fields
        c = ray.get(learner.counters.remote())
        self.updates = self.start_updates = int(c["updates"])
        self.fragments = int(c["fragments"])
        self.failures = 0  # collect/eval requests lost to a dead actor
        self.restarts = 0  # actor restarts noticed (failed request or lost weights)
        self.checkpoint: Any = None
        self.metrics_file: Any = None
        self.bar: Any = None
        self.recorder: Any = None  # a TrainingRecorder, or None
        self.pending: dict[Any, tuple] = {}
        self.inflight_steps = 0
        self._next_actor = 0
        self.steps_per_actor = [0] * len(actors)  # arrived, this session
        self.train_inflight = 0
        self.sent_version = [-1] * len(actors)
        self.version, self.weights = ray.get(learner.publish.remote())
        ev = args.eval_every
        self.next_eval = (self.updates // ev + 1) * ev if ev else None
        ce = args.checkpoint_every
        self.next_ckpt = (self.updates // ce + 1) * ce if ce else None
        self.evals = 0
        self.t0 = time.perf_counter()

    def due(self, steps: int) -> int:
        """Updates owed after `steps` env steps (samples-per-insert ratio)."""
        return math.floor(max(0, steps - self.args.warmup) * self.args.updates_per_step)

    # -- submissions -------------------------------------------------------------------

    def _send_weights(self, i: int) -> None:
        actor = self.actors[i]
        if actor is not None and self.sent_version[i] < self.version:
            actor.set_weights.remote(self.weights, self.version)
            self.sent_version[i] = self.version

    def _busy(self, i: int) -> bool:
        return any(p[0] in ("collect", "eval") and p[1] == i for p in self.pending.values())

    def _submit_collects(self) -> None:
        slack = self.args.updates_per_step * self.args.fragment * len(self.actors)
        n_act = len(self.actors)
        # Round robin from the actor after the last one served: when the rate limit lets
        # only some actors go, every actor still gets its turn.
        for i in [(self._next_actor + j) % n_act for j in range(n_act)]:
            actor = self.actors[i]
            if actor is None or self._busy(i):
                continue
            remaining = self.target - self.env_steps - self.inflight_steps
            if remaining <= 0:
                return
            n = min(self.args.fragment, remaining)
            owed = self.due(self.env_steps + self.inflight_steps + n)
            if owed - (self.updates + self.train_inflight) > slack:
                return  # the learner is behind: hold the actors back
            self._send_weights(i)
            self.pending[actor.collect.remote(n)] = ("collect", i, n, self.sent_version[i])
            self.inflight_steps += n
            self._next_actor = (i + 1) % n_act

    def _submit_train(self) -> None:
        if self.train_inflight:
            return
        k = min(self.due(self.env_steps) - self.updates, TRAIN_CHUNK)
        if k > 0:
            self.pending[self.learner.train.remote(k)] = ("train", k)
            self.train_inflight = k

    def _maybe_eval(self) -> None:
        if self.next_eval is None or self.updates < self.next_eval:
            return
        self.next_eval = (self.updates // self.args.eval_every + 1) * self.args.eval_every
        live = [i for i, a in enumerate(self.actors) if a is not None]
        if live:
            i = live[0]
            self._send_weights(i)
            ref = self.actors[i].evaluate.remote(self.args.eval_episodes, 10_000 * (self.evals + 1))
            self.pending[ref] = ("eval", i, self.updates, self.version)
            self.evals += 1

    # -- results -----------------------------------------------------------------------

    def _write(self, row: dict[str, Any]) -> None:
        self.metrics_file.write(json.dumps(row, allow_nan=False) + "\n")

    def _on_collect(self, ref: Any, i: int, n: int, expected_version: int) -> None:
        ray = self.ray
        self.inflight_steps -= n
        try:
            frag = ray.get(ref)
        except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as e:
            self._on_actor_failure(i, e)
            return
        if frag["version"] < expected_version:
            # The actor was restarted in between (its constructor ran again): resend weights.
            # Its fragment is still a valid transition stream (acting with initial weights).
            self.sent_version[i] = -1
            self.restarts += 1
            print(f"rollout actor {i} was restarted; weights are sent again", file=sys.stderr)
        self.learner.add_fragment.remote(ref)  # the learner pulls the data itself
        self.env_steps += frag["steps"]
        self.steps_per_actor[i] += frag["steps"]
        self.fragments += 1
        eps = frag["episodes"]
        numbers = []  # the run's episode number of each episode in this fragment
        for j in range(len(eps["success"])):
            ep = {k: _jsonable(eps[k][j]) for k in self.fields}
            self.stats.add(ep)
            numbers.append(self.stats.episodes)
            if self.recorder is not None:
                self.recorder.episode(self.env_steps, ep)
            self._write(
                {
                    "kind": "episode",
                    "episode": self.stats.episodes,
                    "actor": i,
                    "env_steps": self.env_steps,
                    "updates": self.updates,
                    "version": frag["version"],
                    **ep,
                }
            )
        if self.recorder is not None:
            for tr in frag.get("traces", []):
                self.recorder.trace(numbers[tr["position"]], tr["tank_energy"], tr["spring_power"])
        if self.bar is not None:
            self.bar.update(frag["steps"])

    def quiesce(self) -> list[dict[str, np.ndarray] | None]:
        """Wait for every collect in flight, count it, then each actor's stream position (None
        for an actor that failed to give it). The learner gets those fragments before any
        later call of ours, so a checkpoint taken next holds them too."""
        ray = self.ray
        for ref, (kind, *rest) in list(self.pending.items()):
            if kind == "collect":
                ray.wait([ref], num_returns=1)
                del self.pending[ref]
                self._on_collect(ref, *rest)
        states: list[dict[str, np.ndarray] | None] = []
        for i, actor in enumerate(self.actors):
            try:
                states.append(ray.get(actor.get_state.remote()) if actor is not None else None)
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as e:
                self._on_actor_failure(i, e)
                states.append(None)
        return states

    def _on_actor_failure(self, i: int, err: Exception) -> None:
        """Ray restarts the actor (max_restarts); it comes back without weights."""
        self.failures += 1
        self.restarts += 1
        self.sent_version[i] = -1
        print(
            f"rollout actor {i} failed ({type(err).__name__}); its fragment is dropped",
            file=sys.stderr,
        )
        try:
            self.ray.get(self.actors[i].ping.remote(), timeout=60)
        except Exception:
            print(f"rollout actor {i} is gone for good", file=sys.stderr)
            self.actors[i] = None
            if all(a is None for a in self.actors):
                raise RuntimeError("all rollout actors died") from err

    def _on_train(self, ref: Any) -> None:
        metrics = self.ray.get(ref)
        self.train_inflight = 0
        self.updates = int(metrics["updates"])
        if self.recorder is not None:
            self.recorder.learner(self.env_steps, metrics)
        self.version, self.weights = self.ray.get(self.learner.publish.remote())
        for i in range(len(self.actors)):
            if not self._busy(i):
                continue
            self._send_weights(i)  # queued behind the current request
        if self.bar is not None:
            self._postfix()
        if self.next_ckpt is not None and self.updates >= self.next_ckpt:
            self.next_ckpt = (self.updates // self.args.checkpoint_every + 1) * (
                self.args.checkpoint_every
            )
            self.checkpoint()
        self._maybe_eval()

    def _on_eval(self, ref: Any, i: int, updates: int, version: int) -> None:
        try:
            res = self.ray.get(ref)
        except (self.ray.exceptions.RayActorError, self.ray.exceptions.ActorUnavailableError) as e:
            self._on_actor_failure(i, e)
            return
        row = {k: [_jsonable(x) for x in res[k]] for k in self.fields}
        means = {f"mean_{k}": float(sum(map(float, res[k])) / len(res[k])) for k in self.fields}
        if self.recorder is not None:
            self.recorder.evaluation(self.env_steps, means)
        self._write(
            {
                "kind": "eval",
                "eval": self.evals,
                "env_steps": self.env_steps,
                "updates": updates,
                "version": version,
                **means,
                "episodes": row,
            }
        )

    def _postfix(self) -> None:
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        s = self.stats
        self.bar.set_postfix(
            upd=self.updates,
            upd_s=f"{(self.updates - self.start_updates) / elapsed:.0f}",
            ep=s.episodes,
            succ=s.successes,
            viol=s.terminal_violations,
            refresh=False,
        )

    def loop(self) -> None:
        final_updates = self.due(self.target)
        while True:
            self._submit_collects()
            self._submit_train()
            if not self.pending:
                if self.env_steps >= self.target and self.updates >= final_updates:
                    break
                if all(a is None for a in self.actors):
                    raise RuntimeError("no rollout actor left")
                continue
            ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=1.0)
            for ref in ready:
                kind, *rest = self.pending.pop(ref)
                if kind == "collect":
                    self._on_collect(ref, *rest)
                elif kind == "train":
                    self._on_train(ref)
                else:
                    self._on_eval(ref, *rest)
            if self.bar is not None and not ready:
                self._postfix()
                self.bar.refresh()
        if self.args.eval_every:
            self.next_eval = self.updates  # a final evaluation of the last weights
            self._maybe_eval()
            for ref in list(self.pending):
                kind, *rest = self.pending.pop(ref)
                if kind == "eval":
                    self._on_eval(ref, *rest)
