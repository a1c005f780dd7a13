"""Where the rollout actors and the learner run: on Ray, or in this process.

The driver only ever calls ``backend.call(handle, method, *args)`` (a request whose result
comes later), ``wait``, ``get``, ``kill`` and two data-path calls: ``publish`` (the learner's
weights for the actors) and ``feed`` (a fragment to the learner). A seed's driver holds a
`LaneHandle` (the learner and its seed's lane) where it names the learner, and talks through a
`LaneBackend`, which puts the lane in front of the learner's per-seed calls. On Ray the weights
travel as one object reference per version and fragments go from the actor to the learner without
passing through the driver; in process, the same calls run at once, in order, which makes a
run easy to step through in a debugger.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


class RayBackend:
    """Actors and learner are Ray actors; requests are object references."""

    def __init__(self) -> None:
        import ray

        self.ray = ray
        self.actor_errors: tuple[type[BaseException], ...] = (
            ray.exceptions.RayActorError,
            ray.exceptions.ActorUnavailableError,
        )
        self.task_error: type[BaseException] = ray.exceptions.RayTaskError

    def learner(
        self, agent_configs: list[dict[str, Any]], num_cpus: float, num_gpus: float, threads: int
    ) -> Any:
        from learner.actor import remote_learner_actor

        cls = remote_learner_actor(num_cpus=num_cpus, num_gpus=num_gpus)
        return cls.remote(agent_configs, None, threads)

    def rollout_actor(self, num_cpus: float, *args: Any, **kwargs: Any) -> Any:
        from actors.rollout import remote_rollout_actor

        return remote_rollout_actor(num_cpus=num_cpus).remote(*args, **kwargs)

    def call(self, handle: Any, method: str, *args: Any) -> Any:
        return getattr(handle, method).remote(*args)

    def get(self, ref: Any, timeout: float | None = None) -> Any:
        return self.ray.get(ref, timeout=timeout)

    def wait(self, refs: list[Any], timeout: float | None) -> list[Any]:
        ready, _ = self.ray.wait(refs, num_returns=1, timeout=timeout)
        return ready

    def publish(self, learner: Any, lane: int) -> tuple[int, Any]:
        return self.ray.get(self.request_publish(learner, lane))

    def request_publish(self, learner: Any, lane: int) -> Any:
        """A reference to (version, weights) as the learner has them once the calls already
        sent to it have run: sent right behind a train chunk, it runs right after it."""
        return learner.publish.remote(lane)

    def feed(self, learner: Any, lane: int, fragment_ref: Any) -> None:
        learner.add_fragment.remote(lane, fragment_ref)  # the learner pulls the data itself

    def kill(self, handle: Any) -> None:
        self.ray.kill(handle)


class _Result:
    """A request that already ran (a fresh object per call, so it can key a dict)."""

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value


class InProcessBackend:
    """Actors and learner are plain objects in this process; each call runs at once."""

    # Nothing is caught as an actor failure: an exception surfaces where it was raised.
    actor_errors: tuple[type[BaseException], ...] = ()
    task_error: type[BaseException] = Exception

    def learner(
        self, agent_configs: list[dict[str, Any]], num_cpus: float, num_gpus: float, threads: int
    ) -> Any:
        from learner.actor import LearnerActor

        # This process's threads stay as they are (the caller's own torch settings).
        return LearnerActor(agent_configs, None, None)

    def rollout_actor(self, num_cpus: float, *args: Any, **kwargs: Any) -> Any:
        from actors.rollout import RolloutActor

        return RolloutActor(*args, **kwargs)

    def call(self, handle: Any, method: str, *args: Any) -> _Result:
        return _Result(getattr(handle, method)(*args))

    def get(self, ref: Any, timeout: float | None = None) -> Any:
        return ref.value if isinstance(ref, _Result) else ref

    def wait(self, refs: list[Any], timeout: float | None) -> list[Any]:
        return refs[:1]

    def publish(self, learner: Any, lane: int) -> tuple[int, Any]:
        return learner.get_weights(lane)

    def request_publish(self, learner: Any, lane: int) -> _Result:
        return _Result(learner.get_weights(lane))

    def feed(self, learner: Any, lane: int, fragment_ref: Any) -> None:
        learner.add_fragment(lane, self.get(fragment_ref))

    def kill(self, handle: Any) -> None:
        pass


@dataclass(frozen=True)
class LaneHandle:
    """One seed (lane) of the learner actor: what a seed's driver calls "the learner"."""

    learner: Any
    lane: int


class LaneBackend:
    """A backend for seeds' drivers: a call on a `LaneHandle` goes to the learner with the
    seed's lane first (`learner.actor.LearnerActor`'s per-seed methods take it first); every
    other call goes to `base` as it is."""

    def __init__(self, base: RayBackend | InProcessBackend) -> None:
        self.base = base
        self.actor_errors = base.actor_errors
        self.task_error = base.task_error

    def call(self, handle: Any, method: str, *args: Any) -> Any:
        if isinstance(handle, LaneHandle):
            return self.base.call(handle.learner, method, handle.lane, *args)
        return self.base.call(handle, method, *args)

    def get(self, ref: Any, timeout: float | None = None) -> Any:
        return self.base.get(ref, timeout)

    def wait(self, refs: list[Any], timeout: float | None) -> list[Any]:
        return self.base.wait(refs, timeout)

    def publish(self, handle: LaneHandle) -> tuple[int, Any]:
        return self.base.publish(handle.learner, handle.lane)

    def request_publish(self, handle: LaneHandle) -> Any:
        return self.base.request_publish(handle.learner, handle.lane)

    def feed(self, handle: LaneHandle, fragment_ref: Any) -> None:
        # On Ray the reference goes on as it is: the learner fetches the data itself.
        self.base.feed(handle.learner, handle.lane, fragment_ref)

    def rollout_actor(self, num_cpus: float, *args: Any, **kwargs: Any) -> Any:
        return self.base.rollout_actor(num_cpus, *args, **kwargs)

    def kill(self, handle: Any) -> None:
        if not isinstance(handle, LaneHandle):  # the learner is the group's, not the seed's
            self.base.kill(handle)
