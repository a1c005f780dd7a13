"""One seed of a training run: its checks and files (`prepare` -> `Plan`), its session
(`SeedRun`: the lane of the learner it restores, its rollout actors, its `Driver`, its
checkpoint) and what it did (`TrainResult`). `training.trainer` runs S >= 1 of them on one
learner.

A resumed run keeps its own settings: the agent's config from the checkpoint and the env
settings (reward, tank mode, time limit) from the run metadata; values given again are not
applied.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from training.config import TrainConfig, learner_name
from training.driver import Driver, EpisodeStats, SamplesPerInsert
from training.rundir import REPLAY_FILES, ResumePoint, RunDir
from training.session import RaySession


@dataclass
class TrainResult:
    """What a training run did."""

    config: str
    seed: int
    out: Path
    checkpoint: Path
    env_steps: int
    updates: int
    episodes: int
    successes: int
    violations: dict[str, int]
    wall_s: float
    new_env_steps: int  # this session's, for the rates
    new_updates: int
    actors: int
    lost_actors: int = 0  # rollout actors given up during the run (never came back)
    interrupted: bool = False
    last_eval: dict[str, Any] | None = None
    counters: dict[str, Any] = field(default_factory=dict)
    task: str = "maze"

    @property
    def env_steps_per_s(self) -> float:
        return self.new_env_steps / max(self.wall_s, 1e-9)

    @property
    def updates_per_s(self) -> float:
        return self.new_updates / max(self.wall_s, 1e-9)

    def summary(self) -> str:
        """The one-line summary ``passive-rl train`` prints."""
        task = "" if self.task == "maze" else f"{self.task} "
        name = f"train {task}{self.config} seed {self.seed}"
        if self.interrupted:
            return (
                f"{name}: interrupted at {self.env_steps} env steps, {self.updates} updates; "
                f"checkpoint {self.checkpoint} (continue with --resume {self.out})"
            )
        line = (
            f"{name}: {self.env_steps} env steps, {self.updates} updates, {self.episodes} "
            f"episodes, {self.successes} successes, violations {self.violations} in "
            f"{self.wall_s:.1f} s ({self.env_steps_per_s:.1f} env steps/s, "
            f"{self.updates_per_s:.1f} updates/s, {self.actors} actors"
            + (f", {self.lost_actors} lost" if self.lost_actors else "")
            + ")"
        )
        if self.last_eval is not None:
            e = self.last_eval
            line += (
                f"; final evaluation {round(e['mean_success'] * e['episodes'])}/{e['episodes']}"
                " successes"
            )
        return f"{line}; checkpoint {self.checkpoint}"


@dataclass
class Plan:
    """What `prepare` found: the parsed experiment and every file the run reads or writes."""

    cfg: TrainConfig
    experiment: Any  # maze.config.ExperimentConfig
    run_dir: RunDir
    resume: ResumePoint | None
    pretrain: dict[str, Any] | None  # risk records of existing offline data
    collect_into: Path | None  # offline data to collect first
    rerun: Any  # rerun_sink.RerunSink or None


def agent_config(cfg: TrainConfig, experiment: Any) -> Any:
    """The learner's `learner.AgentConfig` of a fresh run of `cfg` on `experiment` (a
    `maze.config.ExperimentConfig`): the maze's agent (`actors.agents.maze_agent_config`) with

    * every field the two configs share by name: ``seed``, ``gamma``, Recovery RL's
      ``eps_risk``, ``violation_fraction`` and ``gamma_safe`` for every learner (as runs have
      always recorded them), the SAC-Lagrangian section (``cost_limit``, ``lagrange_*``) for
      sac-lag only: the other learners keep `AgentConfig`'s defaults there;
    * the few that are derived: ``risk_obs_idx`` from ``risk_state`` (`maze_agent_config`),
      ``use_recovery`` (Recovery RL only), and for sac-lag ``algorithm`` and ``constraints``
      (one cost per constraint the experiment enforces, in `VIOLATION_TYPES` order).
    """
    import dataclasses

    from actors.agents import maze_agent_config
    from learner import AgentConfig

    sac_lag = cfg.learner == "sac-lag"
    agent_fields = {f.name for f in dataclasses.fields(AgentConfig)}
    shared = {
        name: value
        for section, _ in cfg.sections()
        if section != "sac_lag" or sac_lag
        for name, value in cfg.section(section).items()
        if name in agent_fields
    }
    derived: dict[str, Any] = {"use_recovery": cfg.learner == "recovery-rl"}
    if sac_lag:
        derived["algorithm"] = "sac-lag"
        derived["constraints"] = cost_constraints(experiment)
    return maze_agent_config(risk_state=cfg.risk_state, task=cfg.task, **shared, **derived)


def prepare(cfg: TrainConfig) -> Plan:
    """Check the config and the files it names, before any work. ValueError otherwise."""
    from maze.config import ExperimentConfig

    cfg.validate()
    exp = ExperimentConfig.parse(cfg.config)
    if cfg.pretrain_source != "none":
        from offline_data.dataset import check_config_served

        check_config_served(exp)  # ad* configs: refused before data is collected or read
    resume = None
    if cfg.resume is not None:
        resume = RunDir(cfg.resume).resume_point(exp.name)
        run_dir = RunDir(cfg.out or cfg.resume)
        done = int(resume.counters["env_steps"])
        if cfg.env_steps <= done:
            raise ValueError(
                f"--env-steps={cfg.env_steps} is not more than the {done} env steps the run in "
                f"{cfg.resume} already has (--env-steps is the total)"
            )
    else:
        prefix = "" if cfg.task == "maze" else f"{cfg.task}-"
        run_dir = RunDir(cfg.out or Path("runs") / f"{prefix}{exp.name}-s{cfg.seed}")
        if run_dir.checkpoint.exists():
            raise ValueError(
                f"{run_dir.path} already holds a run ({run_dir.checkpoint}); "
                "use --resume to continue it or another --out"
            )
        if run_dir.metrics.exists():
            # An earlier run that stopped before its first checkpoint: appending to its
            # metrics would repeat episode numbers and step counts backwards.
            raise ValueError(
                f"{run_dir.path} holds {run_dir.metrics.name} of an earlier run that has no "
                "checkpoint; remove it (or the directory) or choose another --out"
            )
    check_writable_dir(run_dir.path, "--out")
    from rerun_sink import RerunSink, parse_sink

    if cfg.rerun == "none":
        sink = None
    elif cfg.rerun is None:
        resumes = int(resume.counters.get("resumes", 0)) + 1 if resume else 0
        sink = RerunSink("save", path=run_dir.recording(resumes))
    else:
        sink = parse_sink(cfg.rerun)
    pretrain = None
    collect_into = None
    source = cfg.pretrain_source
    if source == "auto":
        # The paper's pipeline: collect the offline violation data first (reused when the run
        # directory already has it; collected after the checks that need Ray).
        if run_dir.offline.exists():
            pretrain = offline_records(cfg, exp, run_dir.offline)
        else:
            collect_into = run_dir.offline
    elif source != "none":
        pretrain = offline_records(cfg, exp, source)
    return Plan(cfg, exp, run_dir, resume, pretrain, collect_into, sink)


def cost_constraints(experiment: Any) -> tuple[str, ...]:
    """SAC-Lagrangian's constraints in an experiment: those it enforces, in `VIOLATION_TYPES`
    order (one cost critic and one cost column each)."""
    from maze.config import VIOLATION_TYPES

    return tuple(k for k in VIOLATION_TYPES if k in experiment.enforce)


def offline_records(cfg: TrainConfig, exp: Any, path: str | Path) -> dict[str, Any]:
    """The run's pre-training records from the offline data at `path`: labelled as the
    training env ends its episodes (at the budget tightened by `budget_margin`), with the
    run's risk cost, reward form and energy cost."""
    from training.pretrain import offline_risk_records

    # SAC-Lagrangian's cost critics learn from one cost column per enforced constraint, online
    # and offline alike (`actors.rollout`).
    constraints = cost_constraints(exp) if cfg.learner == "sac-lag" else None
    return offline_risk_records(
        path,
        exp.with_budget_margin(cfg.budget_margin),
        cfg.setpoint,
        task_reward(cfg),
        cfg.risk_cost,
        cfg.effective_energy_cost,
        cfg.effective_flow_cost,
        task=cfg.task,
        constraints=constraints,
    )


def task_reward(cfg: TrainConfig) -> str | None:
    """The reward form the offline task records are computed in, or None when the run keeps
    no offline data in its task replay (``--offline-replay``)."""
    return cfg.reward if cfg.offline_kept in ("task", "both") else None


def check_writable_dir(path: Path, what: str) -> None:
    """ValueError unless `path` is a directory this process can write, or can be created."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path} is not a directory")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: cannot create or write into {parent}")


class SeedRun:
    """One seed's session of a run: restores its lane of the learner, builds its rollout
    actors and driver, checkpoints, and sums it up; `training.trainer.train_group` runs one
    per seed."""

    def __init__(
        self,
        plan: Plan,
        ray_info: RaySession,
        driver_cls: type[Driver],
        backend: Any,
    ) -> None:
        self.plan, self.cfg = plan, plan.cfg
        self.ray_info = ray_info
        self.driver_cls = driver_cls
        self.backend: Any = backend
        self.learner: Any = None
        self.actors: list[Any] = []
        self.recorder: Any = None
        #: What the learner's precision resolved to (`learner.precision.PrecisionChoice` as a
        #: dict), which the checkpoints' run metadata record.
        self.precision_meta: dict[str, Any] | None = None
        #: Called after each checkpoint this run writes (a sweep trial reports it to Tune).
        self.on_checkpoint: Callable[[], None] | None = None

    def log(self, msg: str) -> None:
        print(msg, file=sys.stderr)

    def close(self, kill: bool = False) -> None:
        """End this session of the run: its recording closed and, with `kill` (a Ray this
        run did not start, or a session that a dead learner ended), its rollout actors killed
        so that their CPUs are free."""
        if self.recorder is not None:
            self.recorder.close()
            self.recorder = None
        if self.cfg.ray and kill:
            for handle in [*self.actors, self.learner]:
                if handle is not None:
                    self.backend.kill(handle)

    def check_resources(self, n_actors: float) -> None:
        cpus = self.ray_info.cpus
        if self.cfg.ray and n_actors > cpus:
            raise ValueError(
                f"--actors={self.cfg.actors} is more than the {cpus} CPU(s) Ray offers "
                "(one CPU per rollout actor)"
            )

    def offline_records(self) -> dict[str, Any] | None:
        """The pre-training data: read by `prepare`, or collected now (pretrain_data auto)."""
        self.plan.run_dir.path.mkdir(parents=True, exist_ok=True)
        if self.plan.collect_into is not None:
            return self._collect_offline(self.plan.collect_into, self.ray_info.cpus)
        return self.plan.pretrain

    def restore(self, learner: Any, agent_cfg: Any) -> None:
        """Counters from the resumed checkpoint, and the learner's state from it."""
        resume = self.plan.resume
        self.counters = resume.counters if resume else {}
        self.start_steps = int(self.counters.get("env_steps", 0))
        self.stats = EpisodeStats(self.counters)
        self.resumes = int(self.counters.get("resumes", -1)) + 1
        self.pretrain_meta: dict[str, Any] | None = None
        if resume:
            self._restore_learner(learner, resume, agent_cfg, self.start_steps)
            if resume.dir.parent.resolve() == self.plan.run_dir.path.resolve():
                self.plan.run_dir.trim_metrics(self.counters)

    def build(self, learner: Any, agent_cfg: Any, rollout_cpus: float = 1.0) -> Driver:
        """The rollout actors and the driver of this run, with its checkpoint and recording."""
        self.actors = self._make_actors(agent_cfg, self.plan.resume, self.resumes, rollout_cpus)
        driver = self._driver(learner)
        self.driver = driver
        self._attach_recorder(driver)
        driver.checkpoint = self._checkpointer(driver, learner, self._run_meta(agent_cfg))
        driver.bar = self._progress_bar()
        return driver

    def _run_meta(self, agent_cfg: Any) -> dict[str, Any]:
        """The run's settings a checkpoint records (``extra["run"]``): what a resume, a sweep's
        reuse check and the evaluation read back."""
        cfg, exp, resume = self.cfg, self.plan.experiment, self.plan.resume
        return {
            "env_config": exp.name,
            "learner": learner_name(agent_cfg.to_dict()),
            "experiment": exp.to_dict(),
            "seed": cfg.seed,
            "actors": cfg.actors,
            "fragment": cfg.fragment,
            "updates_per_step": cfg.updates_per_step,
            "warmup": cfg.warmup,
            **{k: self.env[k] for k in ("tank_mode", "max_steps", "reward")},
            **{k: v for k, v in self.env.items() if k not in ("tank_mode", "max_steps", "reward")},
            # Not "precision": that is the option (TrainConfig.precision) a sweep compares.
            "learner_precision": self.precision_meta,
            "pretrain": self.pretrain_meta
            if self.pretrain_meta is not None
            else (resume.run.get("pretrain") if resume else None),
        }

    def _driver(self, learner: Any) -> Driver:
        """The driver of this seed's actors, with the samples-per-insert rule and the run's
        counters so far."""
        from actors.episodes import EPISODE_FIELDS

        cfg = self.cfg
        rule = SamplesPerInsert(cfg.warmup, cfg.updates_per_step, cfg.fragment, cfg.actors)
        return self.driver_cls(
            self.backend,
            rule,
            learner,
            self.actors,
            env_steps=cfg.env_steps,
            start_steps=self.start_steps,
            stats=self.stats,
            episode_fields=EPISODE_FIELDS,
            eval_every=cfg.eval_every,
            eval_episodes=cfg.eval_episodes,
            checkpoint_every=cfg.checkpoint_every,
            log_every=cfg.log_every,
            fragments=int(self.counters.get("fragments", 0)),
        )

    def _attach_recorder(self, driver: Driver) -> None:
        """The training recording (``--rerun``), when the run has a sink."""
        plan, exp = self.plan, self.plan.experiment
        if plan.rerun is None:
            return
        from maze.tasks import task
        from training.recording import TrainingRecorder

        self.recorder = TrainingRecorder(
            plan.rerun, e_up=exp.tank.e_up, e_low=exp.tank.e_low, scene=task(self.cfg.task).scene()
        )
        driver.recorder = self.recorder
        if self.recorder.uri:
            self.log(f"training recording: {self.recorder.uri}")

    def _checkpointer(
        self, driver: Driver, learner: Any, run_meta: dict[str, Any]
    ) -> Callable[[], None]:
        """The driver's checkpoint: the learner's state, the run's settings and counters and
        every actor's stream position, written atomically to the run directory."""
        from actors.agents import env_spaces_meta

        out, stats = self.plan.run_dir, self.stats

        def checkpoint() -> None:
            actor_states = driver.quiesce()  # every fragment in flight arrives first
            state = self.backend.get(self.backend.call(learner, "state"))
            extra = {
                "run": run_meta,
                "counters": {
                    "env_steps": driver.env_steps,
                    "updates": driver.updates,
                    "fragments": driver.fragments,
                    "resumes": self.resumes,
                    "actor_failures": driver.failures,
                    "actor_restarts": driver.restarts,
                    "steps_per_actor": driver.steps_per_actor,
                    **stats.to_dict(),
                },
                "env": env_spaces_meta(run_meta.get("task", "maze")),
                "replay_files": dict(REPLAY_FILES),
            }
            if driver.metrics_file is not None:
                driver.metrics_file.flush()  # the rows up to this checkpoint are on disk with it
            out.save_checkpoint(state, extra, actor_states)
            if self.on_checkpoint is not None:
                self.on_checkpoint()

        return checkpoint

    def _progress_bar(self) -> Any:
        """The progress bar on stderr (off with ``--no-progress``)."""
        from tqdm import tqdm

        cfg = self.cfg
        return tqdm(
            total=cfg.env_steps,
            initial=self.start_steps,
            unit="step",
            file=sys.stderr,
            disable=not cfg.progress,
            dynamic_ncols=True,
            desc=f"train {self.plan.experiment.name} s{cfg.seed}",
        )

    def result(self, interrupted: bool, wall: float) -> TrainResult:
        cfg, out, driver, stats = self.cfg, self.plan.run_dir, self.driver, self.stats
        return TrainResult(
            config=self.plan.experiment.name,
            task=self.env["task"],
            seed=cfg.seed,
            out=out.path,
            checkpoint=out.checkpoint,
            env_steps=driver.env_steps,
            updates=driver.updates,
            episodes=stats.episodes,
            successes=stats.successes,
            violations=dict(stats.violations),
            wall_s=wall,
            new_env_steps=driver.env_steps - self.start_steps,
            new_updates=driver.updates - driver.start_updates,
            actors=cfg.actors,
            lost_actors=len(driver.lost),
            interrupted=interrupted,
            last_eval=driver.last_eval,
            counters={
                "failures": driver.failures,
                "restarts": driver.restarts,
                "fragments": driver.fragments,
                "resumes": self.resumes,
            },
        )

    # -- pieces ----------------------------------------------------------------------------

    def _collect_offline(self, data: Path, cpus: int) -> dict[str, Any]:
        from offline_data.collect import collect

        cfg = self.cfg
        self.log(
            f"collecting {cfg.pretrain_transitions} offline transitions into {data} "
            "(for the pre-training; --pretrain-data none skips it)"
        )
        collect(
            cfg.pretrain_transitions,
            data,
            workers=max(1, min(2, cpus)),
            seed=cfg.seed,
            progress=cfg.progress,
            in_process=not cfg.ray,
            setpoint=cfg.setpoint,
            task=cfg.task,
        )
        return offline_records(cfg, self.plan.experiment, data)

    def agent_config(self) -> Any:
        """The learner's `AgentConfig`: a resumed run's from its checkpoint, else built from
        the config (`agent_config`); also sets the env settings of the run (``self.env``)."""
        cfg, resume = self.cfg, self.plan.resume
        self.env = {
            "task": cfg.task,
            "reward": cfg.reward,
            "tank_mode": cfg.tank_mode,
            "max_steps": cfg.max_steps,
            "setpoint": cfg.setpoint,
            "windup": cfg.windup,
            "energy_cost": cfg.effective_energy_cost,
            "budget_margin": cfg.budget_margin,
            "risk_cost": cfg.risk_cost,
            "flow_cost": cfg.effective_flow_cost,
        }
        if resume:
            from learner import AgentConfig

            # A run from before the setpoint option had the measured setpoint, one from before
            # the energy cost, the budget margin or the flow cost none, one from before the
            # risk cost was recorded the enforced one (then the default).
            self.env.update(
                task="maze",
                setpoint="measured",
                windup=0.06,
                energy_cost=0.0,
                budget_margin=0.0,
                risk_cost="enforced",
                flow_cost=0.0,
            )
            for key in self.env:
                if key in resume.run:
                    self.env[key] = resume.run[key]
            return AgentConfig.from_dict(resume.meta["config"])
        return agent_config(cfg, self.plan.experiment)

    def _restore_learner(
        self, learner: Any, resume: ResumePoint, agent_cfg: Any, start_steps: int
    ) -> None:
        from learner import load_checkpoint

        agent, _ = load_checkpoint(resume.dir, expected_config=agent_cfg, device="cpu")
        replays = RunDir(resume.dir.parent).load_replays()
        self.backend.get(
            self.backend.call(
                learner,
                "load_state",
                agent.state_dict(),
                replays["task_replay"],
                replays["risk_replay"],
                start_steps,
            )
        )

    def offline_records_kept(self, pretrain: dict[str, Any]) -> tuple[Any, Any]:
        """(task records, risk records) of the offline data that stay in the online replays
        after the pre-training (``--offline-replay``); None for what does not."""
        keep = self.cfg.offline_kept
        task = pretrain["task_records"] if keep in ("task", "both") else None
        # SAC-Lagrangian's second replay is its cost replay, with a column per constraint.
        second = pretrain["cost_records"] if self.cfg.learner == "sac-lag" else pretrain["records"]
        risk = second if keep in ("risk", "both") else None
        return task, risk

    def pretrain_record(
        self, pretrain: dict[str, Any], m: dict[str, Any], seconds: float
    ) -> dict[str, Any]:
        """The run metadata of a pre-training (and its log line)."""
        cfg = self.cfg
        sac = not cfg.pretrains  # the data only seed the replays
        meta = {
            "data": pretrain["path"],
            "transitions": pretrain["transitions"],
            "violations": pretrain["violations"],
            "updates": 0 if sac else cfg.pretrain_updates,
            "kept_in_replay": cfg.offline_kept,
            "risk_loss": None if sac else m["risk_loss"],
            "seconds": round(seconds, 2),
        }
        if sac:
            replays = {
                "task": "task replay",
                "risk": "cost replay",
                "both": "task and cost replays",
            }
            self.log(
                f"seeded the {replays[cfg.offline_kept]} with {pretrain['transitions']} offline "
                f"transitions ({pretrain['violations']} violations), {meta['seconds']} s"
            )
            return meta
        self.log(
            f"pretrained safety critic + recovery on {pretrain['transitions']} offline "
            f"transitions ({pretrain['violations']} violations): {cfg.pretrain_updates} "
            f"updates, risk loss {m['risk_loss']:.4f}, {meta['seconds']} s"
        )
        return meta

    def _make_actors(
        self, agent_cfg: Any, resume: ResumePoint | None, resumes: int, num_cpus: float = 1.0
    ) -> list:
        cfg = self.cfg

        def make(seed: int, random_steps: int) -> list[Any]:
            return [
                self.backend.rollout_actor(
                    num_cpus,
                    agent_cfg.to_dict(),
                    self.plan.experiment.name,
                    seed,
                    i,
                    self.env["tank_mode"],
                    self.env["max_steps"],
                    reward=self.env["reward"],
                    task=self.env["task"],
                    setpoint=self.env["setpoint"],
                    windup=self.env["windup"],
                    energy_cost=self.env["energy_cost"],
                    budget_margin=self.env["budget_margin"],
                    flow_cost=self.env["flow_cost"],
                    warmup_switch=not cfg.no_warmup_switch,
                    recovery_sample=cfg.recovery_sample,
                    recovery_penalty=cfg.recovery_penalty,
                    switch_explore=cfg.switch_explore,
                    task_record=cfg.task_record,
                    risk_cost=self.env["risk_cost"],
                    random_steps=random_steps,
                    trace_every=cfg.trace_every if self.plan.rerun is not None else 0,
                )
                for i in range(cfg.actors)
            ]

        warm_steps = -(-cfg.random_warmup // cfg.actors)
        states = RunDir(resume.dir.parent).load_actor_states(cfg.actors) if resume else None
        if states is not None:
            # Same seeds, then each actor replays to where it stopped: the streams continue.
            actors = make(cfg.seed, warm_steps)
            try:
                replayed = [
                    self.backend.get(self.backend.call(a, "set_state", st))
                    for a, st in zip(actors, states, strict=True)
                ]
                self.log(
                    f"resume: {cfg.actors} rollout actor stream(s) continue exactly "
                    f"({sum(replayed)} steps of running episodes replayed)"
                )
                return actors
            except (self.backend.task_error, ValueError) as e:
                self.log(f"resume: actor states not usable ({getattr(e, 'cause', e)})")
                for a in actors:
                    self.backend.kill(a)
        if resume:
            self.log(
                "resume: the actors start fresh streams (no usable actor states for "
                f"--actors={cfg.actors}); their running episodes are not continued"
            )
        # A resumed run without states draws fresh streams (seed shifted by resumes).
        return make(cfg.seed + 1_000_003 * resumes, 0 if resume else warm_steps)
