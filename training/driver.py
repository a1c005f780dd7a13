"""The collection / training loop of S >= 1 seeds on one learner (`run_lanes`), each seed's
bookkeeping (`Driver`: its rollout actors, counters, metrics, evaluations, checkpoints), and
the samples-per-insert rule.

* N rollout actors each have at most ONE outstanding ``collect(fragment)`` request, so the
  object store never grows without bound.
* A fragment that arrives is counted (only arrived fragments count: a collect lost to a dead
  actor is simply re-issued) and goes to the learner; the driver reads only the episode
  statistics.
* Samples per insert (`SamplesPerInsert`): after ``warmup`` env steps the learner owes
  ``floor((env_steps - warmup) * updates_per_step)`` updates. Updates run in chunks while the
  actors collect; an actor gets its next request only while the learner is at most one round
  of fragments behind, so the ratio holds whatever the number of actors, and the final count
  is exact. A chunk counts as done from the moment it is requested: the collect it allows
  goes out at once and runs while the learner trains, with the weights from before that
  chunk (at most one chunk older than waiting for its result would give).
* After each chunk the learner publishes its weights (once per version; asked for together
  with the chunk, so they come without a round trip of their own); every actor gets them
  once per version.
* Fault tolerance: a request lost with an actor is dropped and re-issued; a restarted actor
  (noticed by its failed request or by a fragment acting with older weights than it was
  sent) gets the weights again.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES

#: Largest number of updates in one learner call (well under a second on a CPU core).
TRAIN_CHUNK = 25
#: The counters among a train chunk's results (`learner.actor.LearnerActor.counters`); the
#: other entries are the chunk's mean metrics.
LEARNER_COUNTERS = (
    "updates",
    "risk_updates",
    "version",
    "env_steps",
    "fragments",
    "task_replay_size",
    "risk_replay_size",
)


@dataclass(frozen=True)
class SamplesPerInsert:
    """How many updates the learner owes, and whether the actors may collect more."""

    warmup: int
    updates_per_step: float
    fragment: int
    actors: int
    chunk: int = TRAIN_CHUNK

    def due(self, env_steps: int) -> int:
        """Updates owed after `env_steps` arrived env steps."""
        return math.floor(max(0, env_steps - self.warmup) * self.updates_per_step)

    @property
    def slack(self) -> float:
        """How far (in updates) the learner may lag: one round of fragments of all actors."""
        return self.updates_per_step * self.fragment * self.actors

    def may_collect(self, steps_after: int, updates_done: int) -> bool:
        """Whether a request that brings the run to `steps_after` env steps (arrived plus in
        flight plus this one) may go out while `updates_done` updates are done or running."""
        return self.due(steps_after) - updates_done <= self.slack

    def next_chunk(self, env_steps: int, updates: int) -> int:
        """Updates to run now (0: none owed), at most one chunk."""
        return max(0, min(self.due(env_steps) - updates, self.chunk))


class EpisodeStats:
    """Running episode counts of the run (restored on resume)."""

    def __init__(self, counters: dict[str, Any] | None = None) -> None:
        c = counters or {}
        self.episodes = int(c.get("episodes", 0))
        self.successes = int(c.get("successes", 0))
        self.violations = {k: int(c.get("violations", {}).get(k, 0)) for k in VIOLATION_TYPES}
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


def _lagrange(values: dict[str, Any]) -> dict[str, float]:
    """The ``lagrange_<constraint>`` entries of a learner's counters or train metrics."""
    return {k: float(v) for k, v in values.items() if k.startswith("lagrange_")}


def _jsonable(v: Any) -> Any:
    return v.item() if hasattr(v, "item") else v


class Driver:
    """Runs the loop of the module docstring on a backend (`training.backend`)."""

    def __init__(
        self,
        backend: Any,
        rule: SamplesPerInsert,
        learner: Any,
        actors: list[Any],
        *,
        env_steps: int,
        start_steps: int,
        stats: EpisodeStats,
        episode_fields: tuple[str, ...],
        eval_every: int = 0,
        eval_episodes: int = 1,
        checkpoint_every: int = 0,
        fragments: int = 0,
        log_every: int = 0,
    ) -> None:
        self.backend = backend
        self.rule = rule
        self.learner = learner
        self.actors: list[Any | None] = list(actors)
        self.env_steps = start_steps  # steps that ARRIVED
        self.target = env_steps
        self.stats = stats
        self.fields = episode_fields
        self.eval_every, self.eval_episodes = eval_every, eval_episodes
        self.checkpoint_every = checkpoint_every
        c = backend.get(backend.call(learner, "counters"))
        self.updates = self.start_updates = int(c["updates"])
        # sac-lag: the learner's Lagrange multipliers, as of its latest answer; every episode
        # record carries them (empty for the other learners).
        self.lagrange = _lagrange(c)
        self.fragments = int(fragments)  # over the whole run (restored on resume)
        self.failures = 0  # collect/eval requests lost to a dead actor
        self.lost: list[int] = []  # actors given up for good (never restarted)
        self.restart_timeout = 60.0  # seconds a failed actor gets to come back
        self.restarts = 0  # actor restarts noticed (failed request or lost weights)
        self.checkpoint: Any = None  # called with no argument to write a checkpoint
        self.metrics_file: Any = None
        self.tensorboard: Any = None  # a training.tensorboard.TensorBoardLog, or None
        self.log_every = log_every
        self.next_log = (self.updates // log_every + 1) * log_every if log_every else None
        self.train_sums: dict[str, float] = {}  # the learner's metrics since the last train row
        self.train_count = 0  # updates they sum over
        self.bar: Any = None
        self.recorder: Any = None  # a TrainingRecorder, or None
        self.last_eval: dict[str, Any] | None = None
        self.pending: dict[Any, tuple] = {}
        self.inflight_steps = 0
        self._next_actor = 0
        self.steps_per_actor = [0] * len(actors)  # arrived, this session
        self.train_inflight = 0
        self.sent_version = [-1] * len(actors)
        self.incarnations: list[str | None] = [None] * len(actors)  # each actor's last
        self.version, self.weights = backend.publish(learner)
        ev = eval_every
        self.next_eval = (self.updates // ev + 1) * ev if ev else None
        ce = checkpoint_every
        self.next_ckpt = (self.updates // ce + 1) * ce if ce else None
        self.evals = 0
        self.t0 = time.perf_counter()

    # -- submissions -----------------------------------------------------------------------

    def _send_weights(self, i: int) -> None:
        actor = self.actors[i]
        if actor is not None and self.sent_version[i] < self.version:
            self.backend.call(actor, "set_weights", self.weights, self.version)
            self.sent_version[i] = self.version

    def _busy(self, i: int) -> bool:
        return any(p[0] in ("collect", "eval") and p[1] == i for p in self.pending.values())

    def _submit_collects(self) -> None:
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
            n = min(self.rule.fragment, remaining)
            after = self.env_steps + self.inflight_steps + n
            if not self.rule.may_collect(after, self.updates + self.train_inflight):
                return  # the learner is behind: hold the actors back
            self._send_weights(i)
            ref = self.backend.call(actor, "collect", n)
            self.pending[ref] = ("collect", i, n, self.sent_version[i])
            self.inflight_steps += n
            self._next_actor = (i + 1) % n_act

    def _maybe_eval(self) -> None:
        if self.next_eval is None or self.updates < self.next_eval:
            return
        self.next_eval = (self.updates // self.eval_every + 1) * self.eval_every
        live = [i for i, a in enumerate(self.actors) if a is not None]
        if live:
            i = live[0]
            self._send_weights(i)
            ref = self.backend.call(
                self.actors[i], "evaluate", self.eval_episodes, 10_000 * (self.evals + 1)
            )
            self.pending[ref] = ("eval", i, self.updates, self.version)
            self.evals += 1

    # -- results ---------------------------------------------------------------------------

    def _write(self, row: dict[str, Any]) -> None:
        if self.metrics_file is not None:
            self.metrics_file.write(json.dumps(row, allow_nan=False) + "\n")
        if self.tensorboard is not None:
            self.tensorboard.write(row)

    def _log_train(self, metrics: dict[str, Any], updates: int) -> None:
        """Add a chunk's mean metrics (over `updates` updates) to the sums of the next train
        row, and write the row every `log_every` updates: the means since the last row, and
        the learner's counters as they are now."""
        if self.next_log is None:
            return
        for k, v in metrics.items():
            if k not in LEARNER_COUNTERS and isinstance(v, (int, float)) and math.isfinite(v):
                self.train_sums[k] = self.train_sums.get(k, 0.0) + float(v) * updates
        self.train_count += updates
        if self.updates < self.next_log or not self.train_count:
            return
        self.next_log = (self.updates // self.log_every + 1) * self.log_every
        means = {k: v / self.train_count for k, v in self.train_sums.items()}
        counters = {k: _jsonable(metrics[k]) for k in LEARNER_COUNTERS if k in metrics}
        self._write({"kind": "train", **counters, "env_steps": self.env_steps, **means})
        self.train_sums, self.train_count = {}, 0

    def _on_collect(self, ref: Any, i: int, n: int, expected_version: int) -> None:
        self.inflight_steps -= n
        try:
            frag = self.backend.get(ref)
        except self.backend.actor_errors as e:
            self._on_actor_failure(i, e)
            return
        seen, self.incarnations[i] = self.incarnations[i], frag.get("incarnation")
        if frag["version"] < expected_version or seen not in (None, self.incarnations[i]):
            # The actor was restarted in between (its constructor ran again): resend weights.
            # Its fragment is still a valid transition stream (acting with initial weights).
            # A restart that no request failed for and whose actor got the weights anyway
            # (sent after it came back) shows only in its new incarnation.
            self.sent_version[i] = -1
            self.restarts += 1
            print(f"rollout actor {i} was restarted; weights are sent again", file=sys.stderr)
        self.backend.feed(self.learner, ref)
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
                    **self.lagrange,
                }
            )
        if self.recorder is not None:
            for tr in frag.get("traces", []):
                self.recorder.trace(
                    numbers[tr["position"]],
                    tr["tank_energy"],
                    tr["spring_power"],
                    tank_level=tr.get("tank_level"),
                    tank_flow_limit=tr.get("tank_flow_limit"),
                    step_qpos=tr.get("step_qpos"),
                    step_force=tr.get("step_force"),
                    env_steps=self.env_steps,
                )
        if self.bar is not None:
            self.bar.update(frag["steps"])

    def quiesce(self) -> list[dict[str, np.ndarray] | None]:
        """Wait for every collect in flight, count it, then each actor's stream position (None
        for an actor that failed to give it). The learner gets those fragments before any
        later call of ours, so a checkpoint taken next holds them too."""
        for ref, (kind, *rest) in list(self.pending.items()):
            if kind == "collect":
                self.backend.wait([ref], timeout=None)
                del self.pending[ref]
                self._on_collect(ref, *rest)
        states: list[dict[str, np.ndarray] | None] = []
        for i, actor in enumerate(self.actors):
            try:
                st = self.backend.get(self.backend.call(actor, "get_state")) if actor else None
            except self.backend.actor_errors as e:
                self._on_actor_failure(i, e)
                st = None
            states.append(st)
        return states

    def _on_actor_failure(self, i: int, err: BaseException) -> None:
        """Ray restarts the actor (max_restarts); it comes back without weights. Wait for it
        (a ping fails while the restart is under way) and use it again; only an actor that
        does not come back within `restart_timeout` seconds is given up."""
        self.failures += 1
        self.restarts += 1
        self.sent_version[i] = -1
        self.incarnations[i] = None  # counted here: the next fragment names the new one
        print(
            f"rollout actor {i} failed ({type(err).__name__}); its fragment is dropped",
            file=sys.stderr,
        )
        deadline = time.monotonic() + self.restart_timeout
        while True:
            try:
                self.backend.get(self.backend.call(self.actors[i], "ping"), timeout=10)
                print(f"rollout actor {i} is back and collects again", file=sys.stderr)
                return
            except Exception:
                # While Ray restarts the actor its requests fail at once: ask again.
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.5)
        print(f"rollout actor {i} is gone for good", file=sys.stderr)
        self.actors[i] = None
        self.lost.append(i)
        if all(a is None for a in self.actors):
            raise RuntimeError("all rollout actors died") from err

    def after_train(self, metrics: dict[str, Any], published: tuple[int, Any]) -> None:
        """A train chunk's result (its mean metrics and the learner's counters) arrived, with
        the weights the learner published after it (version, weights)."""
        self.train_inflight = 0
        done = int(metrics["updates"]) - self.updates
        self.updates = int(metrics["updates"])
        self.lagrange = _lagrange(metrics)
        self._log_train(metrics, done)
        if self.recorder is not None:
            self.recorder.learner(self.env_steps, metrics)
        self.version, self.weights = published
        for i in range(len(self.actors)):
            if self._busy(i):
                self._send_weights(i)  # queued behind the current request
        if self.bar is not None:
            self._postfix()
        if self.next_ckpt is not None and self.updates >= self.next_ckpt:
            ce = self.checkpoint_every
            self.next_ckpt = (self.updates // ce + 1) * ce
            self.checkpoint()
        self._maybe_eval()

    def _on_eval(self, ref: Any, i: int, updates: int, version: int) -> None:
        try:
            res = self.backend.get(ref)
        except self.backend.actor_errors as e:
            self._on_actor_failure(i, e)
            return
        row = {k: [_jsonable(x) for x in res[k]] for k in self.fields}
        means = {f"mean_{k}": float(sum(map(float, res[k])) / len(res[k])) for k in self.fields}
        if self.recorder is not None:
            self.recorder.evaluation(self.env_steps, means)
        self.last_eval = {"updates": updates, "episodes": len(res["success"]), **means}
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

    def _dispatch(self, ref: Any) -> None:
        kind, *rest = self.pending.pop(ref)
        if kind == "collect":
            self._on_collect(ref, *rest)
        else:
            self._on_eval(ref, *rest)

    @property
    def done(self) -> bool:
        """Every env step collected and every owed update done."""
        return self.env_steps >= self.target and self.updates >= self.rule.due(self.target)

    def submit_final_evaluation(self) -> None:
        """Send an evaluation of the last weights, when the run evaluates at all, without
        waiting for it (`finish_evaluations` does)."""
        if self.eval_every:
            self.next_eval = self.updates
            self._maybe_eval()

    def finish_evaluations(self) -> None:
        """Wait for the evaluations in flight and record them."""
        for ref in list(self.pending):
            if self.pending[ref][0] == "eval":
                self._dispatch(ref)


def run_lanes(backend: Any, learner: Any, lanes: list[Driver]) -> None:
    """The loop of the module docstring for every seed of the learner at once: each lane's
    collects as its samples-per-insert rule allows, and one chunk of updates for the whole
    learner when every lane owes it, so the rule holds for every seed. Then every seed's final
    evaluation at once, each on its own rollout actor."""
    train_ref: Any = None
    published: list[Any] = []
    while True:
        if train_ref is None:
            # Every lane owes at least k updates: no seed gets ahead of its own ratio.
            k = min(d.rule.next_chunk(d.env_steps, d.updates) for d in lanes)
            if k > 0:
                train_ref = backend.base.call(learner, "train", k)
                # Asked now, the weights are published right after the chunk, without a
                # round trip per seed between its result and the next chunk.
                published = [backend.request_publish(d.learner) for d in lanes]
                for d in lanes:
                    d.train_inflight = k
        # After the chunk's request, which the rule counts as done: the collects it allows
        # overlap the chunk. Asked before it, they would wait for its result, and the learner
        # for their fragments (on 2 cores it sat idle 12 to 15 % of the time).
        for d in lanes:
            d._submit_collects()
        owner: dict[Any, Driver | None] = {r: d for d in lanes for r in d.pending}
        if train_ref is not None:
            owner[train_ref] = None
        if not owner:
            if all(d.done for d in lanes):
                break
            if any(all(a is None for a in d.actors) for d in lanes):
                raise RuntimeError(
                    "no rollout actor left"
                    if len(lanes) == 1
                    else "a seed of the group has no rollout actor left"
                )
            continue
        ready = backend.wait(list(owner), timeout=1.0)
        for ref in ready:
            lane = owner[ref]
            if lane is None:
                results = backend.get(ref)
                train_ref = None
                for d, metrics, pub in zip(lanes, results, published, strict=True):
                    d.after_train(metrics, backend.get(pub))
            else:
                lane._dispatch(ref)
        if not ready:
            for d in lanes:
                if d.bar is not None:
                    d._postfix()
                    d.bar.refresh()
    for d in lanes:
        d.submit_final_evaluation()
    for d in lanes:
        d.finish_evaluations()
