"""Fixed-capacity NumPy ring buffers for the task and the risk replay.

Per SAFE_RL.md the two buffers see different actions for the same environment step:

* TaskReplay stores the PROPOSED task action (s, a_task, r, s', done). When recovery took over,
  the task policy thus learns that its risky proposal led where recovery went (relabelling).
* RiskReplay stores the EXECUTED action (s, a_exec, c, s', done), since the safety critic must
  model what the robot actually did.

`split_transition` turns one step (or a fragment of steps) into the two records; actors call it
and push both dicts with `add_batch`.

`done` is termination only (violation or goal). A time-limit truncation is NOT done: the
value of s' still counts, so pass gymnasium's `terminated`, never `terminated or truncated`,
and pass the real final observation as next_obs (not the auto-reset one).

Storage: one float32 row per transition, fields side by side in the order of `fields`
(obs, action, reward or cost, next_obs, done; see `row_layout`). A sample is then a single
gather of whole rows, and `sample_rows` hands the learner those packed rows directly.

Memory: the array is allocated at construction with np.zeros. On Linux that maps zero pages
that are committed only when written, so a 1M-capacity buffer costs RAM in proportion to
what has been stored (about 100 bytes per transition for the 9-D maze observation).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from learner.config import AgentConfig

Batch = dict[str, np.ndarray]


def row_layout(obs_dim: int, act_dim: int, signal_dim: int = 1) -> dict[str, slice]:
    """Columns of each field in a packed row; the signal is "reward" or "cost" by buffer, so
    it is named "signal" here. Both buffers share this layout; a `CostReplay` has one signal
    column per constraint (`signal_dim`)."""
    widths = {
        "obs": obs_dim,
        "action": act_dim,
        "signal": signal_dim,
        "next_obs": obs_dim,
        "done": 1,
    }
    out, start = {}, 0
    for name, width in widths.items():
        out[name] = slice(start, start + width)
        start += width
    return out


class _RingBuffer:
    """Shared ring logic; subclasses name the scalar signal (reward or cost)."""

    signal: str  # name of the per-step scalar field

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        capacity: int = 1_000_000,
        signal_dim: int | None = None,
    ) -> None:
        # signal_dim None: a scalar signal per transition; an int: a vector of that length.
        if capacity < 1:
            raise ValueError(f"capacity={capacity} is invalid; expected an integer >= 1")
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.capacity = capacity
        self._shapes: dict[str, tuple[int, ...]] = {
            "obs": (obs_dim,),
            "action": (act_dim,),
            self.signal: () if signal_dim is None else (int(signal_dim),),
            "next_obs": (obs_dim,),
            "done": (),
        }
        layout = row_layout(obs_dim, act_dim, 1 if signal_dim is None else int(signal_dim))
        self._cols = {k: layout["signal" if k == self.signal else k] for k in self._shapes}
        self.row_width = layout["done"].stop
        self._rows = np.zeros((capacity, self.row_width), dtype=np.float32)
        # Per-field views of the rows (the signal and done as 1-D columns).
        self._data = {k: self._column(self._rows, k) for k in self._shapes}
        self._ptr = 0  # next slot to write
        self._size = 0

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._shapes)

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        signal: float,
        next_obs: np.ndarray,
        done: bool | float,
    ) -> None:
        """Append one transition."""
        self.add_batch(
            {
                "obs": np.asarray(obs)[None],
                "action": np.asarray(action)[None],
                self.signal: np.asarray([signal]),
                "next_obs": np.asarray(next_obs)[None],
                "done": np.asarray([done]),
            }
        )

    def add_batch(self, batch: Mapping[str, np.ndarray]) -> None:
        """Append a fragment: a dict of arrays with a common leading length n."""
        arrays = self._validate(batch)
        n = len(arrays["obs"])
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` entries would survive anyway
            arrays = {k: v[-self.capacity :] for k, v in arrays.items()}
            n = self.capacity
        slots = (self._ptr + np.arange(n)) % self.capacity
        self._before_write(slots, arrays)
        rows = np.empty((n, self.row_width), dtype=np.float32)
        for k, v in arrays.items():
            rows[:, self._cols[k]] = v.reshape(n, -1)
        self._rows[slots] = rows
        self._ptr = int((self._ptr + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniform sample with replacement, as a dict of per-field arrays."""
        return self._fields(self.sample_rows(batch_size, rng))

    def sample_rows(
        self, batch_size: int, rng: np.random.Generator, out: np.ndarray | None = None
    ) -> np.ndarray:
        """The same draw as `sample` as packed rows (batch_size, row_width), see `row_layout`.

        out: a C-contiguous float32 array of that shape to write into (no allocation).
        """
        self._check_nonempty()
        return self._gather(self._indices(batch_size, rng), out)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays only (no pickle): the stored part of every field plus ring position."""
        out = {k: v[: self._size].copy() for k, v in self._data.items()}
        out["ptr"] = np.asarray(self._ptr, dtype=np.int64)
        out["size"] = np.asarray(self._size, dtype=np.int64)
        out["capacity"] = np.asarray(self.capacity, dtype=np.int64)
        return out

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore exactly; capacity and dims must match this buffer."""
        missing = sorted({*self._shapes, "ptr", "size", "capacity"} - set(state))
        if missing:
            raise ValueError(f"{type(self).__name__}.load_state_dict: missing keys {missing}")
        capacity, size, ptr = (int(state[k]) for k in ("capacity", "size", "ptr"))
        if capacity != self.capacity:
            # A different capacity would change which slot gets overwritten next.
            raise ValueError(
                f"{type(self).__name__}.load_state_dict: capacity {capacity} in state, "
                f"buffer has {self.capacity}"
            )
        if not (0 <= size <= capacity and 0 <= ptr < capacity):
            raise ValueError(f"invalid ring position size={size} ptr={ptr}")
        for k, shape in self._shapes.items():
            arr = np.asarray(state[k])
            if arr.shape != (size, *shape):
                raise ValueError(
                    f"{type(self).__name__}.load_state_dict: {k!r} has shape {arr.shape}, "
                    f"expected {(size, *shape)}"
                )
        for k in self._shapes:
            self._data[k][:] = 0.0
            self._data[k][:size] = state[k]
        self._ptr, self._size = ptr, size
        self._after_load()

    # -- hooks and helpers -------------------------------------------------------------

    def _before_write(self, slots: np.ndarray, arrays: Batch) -> None:
        pass

    def _after_load(self) -> None:
        pass

    def _indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, self._size, size=batch_size)

    def _gather(self, idx: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if out is None:
            out = np.empty((len(idx), self.row_width), dtype=np.float32)
        elif out.shape != (len(idx), self.row_width) or out.dtype != np.float32:
            raise ValueError(
                f"out has shape {out.shape} and dtype {out.dtype}; expected "
                f"{(len(idx), self.row_width)} float32"
            )
        # mode="clip" lets take write straight into `out` (the default buffers a copy); every
        # index is in range anyway.
        return np.take(self._rows, idx, axis=0, out=out, mode="clip")

    def _column(self, rows: np.ndarray, field: str) -> np.ndarray:
        col = rows[:, self._cols[field]]
        return col[:, 0] if not self._shapes[field] else col

    def _fields(self, rows: np.ndarray) -> Batch:
        return {k: self._column(rows, k) for k in self._shapes}

    def _check_nonempty(self) -> None:
        if self._size == 0:
            raise ValueError(f"cannot sample from an empty {type(self).__name__}")

    def _validate(self, batch: Mapping[str, np.ndarray]) -> Batch:
        missing = sorted(set(self._shapes) - set(batch))
        extra = sorted(set(batch) - set(self._shapes))
        if missing or extra:
            raise ValueError(
                f"{type(self).__name__}: batch keys must be {list(self._shapes)}; "
                f"missing {missing}, unexpected {extra}"
            )
        arrays = {k: np.asarray(batch[k], dtype=np.float32) for k in self._shapes}
        n = len(arrays["obs"]) if arrays["obs"].ndim > 0 else -1
        for k, shape in self._shapes.items():
            if arrays[k].shape != (n, *shape):
                raise ValueError(
                    f"{type(self).__name__}: {k!r} has shape {arrays[k].shape}, expected "
                    f"{(n, *shape)} (n = len(obs))"
                )
            if not np.all(np.isfinite(arrays[k])):
                raise ValueError(f"{type(self).__name__}: {k!r} contains NaN or inf")
        return arrays


class TaskReplay(_RingBuffer):
    """(obs, action=PROPOSED task action, reward, next_obs, done=terminated)."""

    signal = "reward"


class RiskReplay(_RingBuffer):
    """(obs, action=EXECUTED action, cost, next_obs, done=terminated), violation-enriched batches.

    cost is the constraint indicator in {0, 1} (any value > 0 counts as a violation for
    sampling). A violation ends the episode, so cost > 0 should come with done = 1.
    """

    signal = "cost"

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        capacity: int = 1_000_000,
        violation_fraction: float = 0.3,
    ) -> None:
        if not 0.0 <= violation_fraction < 1.0:
            raise ValueError(
                f"violation_fraction={violation_fraction} is invalid; expected 0 <= x < 1"
            )
        super().__init__(obs_dim, act_dim, capacity)
        self.violation_fraction = violation_fraction
        # Slots holding violations, rebuilt lazily: violations are rare, so most writes leave
        # the cache valid and sampling stays O(batch) instead of O(capacity).
        self._viol_idx: np.ndarray | None = np.empty(0, dtype=np.int64)

    @property
    def num_violations(self) -> int:
        return len(self._violations())

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """round(violation_fraction * batch) draws from violations (if any), the rest uniform."""
        return super().sample(batch_size, rng)

    def _indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        viol = self._violations()
        n_viol = round(self.violation_fraction * batch_size) if len(viol) else 0
        if not n_viol:
            return rng.integers(0, self._size, size=batch_size)
        idx = np.empty(batch_size, dtype=np.int64)
        idx[:n_viol] = viol[rng.integers(0, len(viol), size=n_viol)]
        idx[n_viol:] = rng.integers(0, self._size, size=batch_size - n_viol)
        return idx

    def _violations(self) -> np.ndarray:
        if self._viol_idx is None:
            self._viol_idx = np.flatnonzero(self._data["cost"][: self._size] > 0)
        return self._viol_idx

    def _before_write(self, slots: np.ndarray, arrays: Batch) -> None:
        overwrites_violation = bool(np.any(self._data["cost"][slots] > 0))
        if overwrites_violation or bool(np.any(arrays["cost"] > 0)):
            self._viol_idx = None

    def _after_load(self) -> None:
        self._viol_idx = None


class CostReplay(_RingBuffer):
    """(obs, action=EXECUTED action, cost vector (n_costs,), next_obs, done=terminated), for
    SAC-Lagrangian (`learner.lagrangian`): one cost column per constraint, uniform batches.

    Uniform, unlike `RiskReplay`: the cost critics estimate expected discounted costs that
    the multipliers weigh against the reward, and oversampled violations would bias them.
    """

    signal = "cost"

    def __init__(self, obs_dim: int, act_dim: int, n_costs: int, capacity: int = 1_000_000) -> None:
        if isinstance(n_costs, bool) or not isinstance(n_costs, int) or n_costs < 1:
            raise ValueError(f"n_costs={n_costs!r} is invalid; expected an integer >= 1")
        super().__init__(obs_dim, act_dim, capacity, signal_dim=n_costs)
        self.n_costs = n_costs

    @property
    def num_violations(self) -> int:
        """Stored transitions with any cost > 0."""
        return int(np.count_nonzero(np.any(self._data["cost"][: self._size] > 0, axis=1)))


def split_transition(
    obs: np.ndarray,
    task_action: np.ndarray,
    executed_action: np.ndarray,
    reward: np.ndarray | float,
    cost: np.ndarray | float,
    next_obs: np.ndarray,
    terminated: np.ndarray | bool,
) -> tuple[Batch, Batch]:
    """Split one step (or a fragment with a leading time axis) into (task, risk) records.

    Works on a single step (obs of shape (obs_dim,)) or on n steps (obs of shape
    (n, obs_dim)); the records are always batched, ready for `add_batch`.
    `terminated` must exclude time-limit truncation (see module docstring). `cost` is one
    value per step, or a vector per step (n, n_costs) for a `CostReplay`.
    """
    obs = np.atleast_2d(np.asarray(obs, dtype=np.float32))
    next_obs = np.atleast_2d(np.asarray(next_obs, dtype=np.float32))
    task_action = np.atleast_2d(np.asarray(task_action, dtype=np.float32))
    executed_action = np.atleast_2d(np.asarray(executed_action, dtype=np.float32))
    reward = np.atleast_1d(np.asarray(reward, dtype=np.float32))
    cost = np.atleast_1d(np.asarray(cost, dtype=np.float32))
    done = np.atleast_1d(np.asarray(terminated, dtype=np.float32))
    task = {"obs": obs, "action": task_action, "reward": reward, "next_obs": next_obs, "done": done}
    risk = {"obs": obs, "action": executed_action, "cost": cost, "next_obs": next_obs, "done": done}
    return task, risk


def make_replays(config: AgentConfig) -> tuple[TaskReplay, RiskReplay | CostReplay]:
    """The learner's two buffers with capacities and violation fraction from the config
    (sac-lag: a `CostReplay` with one cost per constraint in place of the risk replay)."""
    task = TaskReplay(config.obs_dim, config.act_dim, config.task_replay_capacity)
    if config.algorithm == "sac-lag":
        n = len(config.constraints)
        return task, CostReplay(config.obs_dim, config.act_dim, n, config.risk_replay_capacity)
    risk = RiskReplay(
        config.obs_dim, config.act_dim, config.risk_replay_capacity, config.violation_fraction
    )
    return task, risk
