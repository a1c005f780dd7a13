"""Behaviour policy for the offline dataset: explore the maze and provoke every kind of violation.

The safety critic is pre-trained on these tuples, so they must contain violations of all three
constraints (force, energy budget, energy flow) next to ordinary exploration. Following the
paper's recipe the policy mixes three kinds of move. It works in *segments*: every few steps it
draws a mode and the segment's parameters, then acts with them until the segment ends.

* ``random`` -- a random displacement per step (uniform in a square whose half-width is drawn
  per segment) with uniformly random stiffnesses: plain exploration, mostly free space.
* ``wall``   -- drive towards the nearest wall and keep pushing into it with a high stiffness
  along the motion: impacts and stiff pushes, the large contact forces.
* ``jump``   -- move with large steps along a sharply turning path (a zigzag or a tight circle,
  so that the arm keeps moving inside the narrow lanes) while switching both stiffnesses between
  300 and 1000 N/m at random steps. A stiff spring chasing a displaced setpoint delivers power
  fast: the flow violations and, over an episode, the drained tank (budget violations).

:data:`DEFAULT_PARAMS` was tuned on the real maze so that about 3.4 % of the transitions are
force violations at 40 N (the paper's 1,363 in 40,000; each ends an episode of the ``agnostic``
collection, so episodes last about 30 steps), while the tank still runs dry in a fair share of
the episodes (small budgets, ``eb4``/``eb6``, more often than ``eb10``). Measured on 6,000
transitions of one worker: force 3.4 %, about 40 episodes per 6,000 steps reach a 4 J budget, 19
a 6 J one, 4 a 10 J one; about 58 % of the steps exceed the -0.5 W flow limit (any brisk motion
does). Random moves on their own give about 1.4 % force violations, wall segments 16 %, jump
segments 2.5 % (the jump segments drain about 0.11 J per step, random moves 0.05 J).
The paper-size run (40,000 transitions, seed 0, 2 workers): 1,378 episodes, 1,375 force
violations (3.44 %), 3,328 steps over the 6 J budget (8.3 %; 269 / 105 / 56 / 28 episodes reach
4 / 6 / 8 / 10 J), 22,691 steps beyond -0.5 W (56.7 %). With half the episodes started along the
corridor (``path_starts`` 0.5, the default of :mod:`offline_data.collect`; :func:`path_start`),
the same run gives 1,097 episodes, 1,071 force violations (2.68 %), 6,912 steps over 6 J and 13
episodes that reach the exit. Since nearly every brisk step breaks a
flow limit, the ``eb<B>-ef<F>`` views hold only the first two or three steps of each episode
(about 2,200 to 3,800 transitions of the 40,000).

The policy knows the maze layout (wall positions), which a learned policy does not: privileged
information is fine for a data-collection policy. It is deterministic given its generator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from maze.env import ACTION_HIGH, ACTION_LOW, DP_MAX, K_MAX, K_MIN
from maze.scene import MazeLayout


class Mode(IntEnum):
    """Move kind of a segment (stored per transition as ``behaviour_mode``)."""

    RANDOM = 0
    WALL = 1
    JUMP = 2


@dataclass(frozen=True)
class BehaviourParams:
    """Mix and ranges of the behaviour policy (all recorded in the dataset metadata)."""

    p_random: float = 0.25
    """Probability that a segment is a random move."""
    p_wall: float = 0.12
    """Probability that a segment seeks the nearest wall and pushes into it."""
    p_jump: float = 0.63
    """Probability that a segment moves with stiffness jumps."""
    segment_steps: tuple[int, int] = (3, 8)
    """Segment length [env steps], inclusive range."""
    random_step: tuple[float, float] = (0.004, 0.03)
    """Random moves: half-width [m] of the square the displacement is drawn from, per segment."""
    wall_step: tuple[float, float] = (0.004, 0.03)
    """Wall seeking: displacement per step towards the wall [m], drawn per segment."""
    wall_stiffness: tuple[float, float] = (800.0, K_MAX)
    """Wall seeking: stiffness along the motion [N/m], drawn per segment."""
    jump_step: tuple[float, float] = (0.02, 0.03)
    """Stiffness jumps: displacement per step [m], drawn per segment."""
    jump_turn: tuple[float, float] = (1.2, np.pi)
    """Stiffness jumps: turn of the direction per step [rad], magnitude drawn per segment, random
    sign. Sharp turns keep the arm moving fast in a small region (a zigzag or a tight circle), so
    that it drains the tank instead of running into the next wall."""
    jump_probability: float = 0.5
    """Stiffness jumps: per-step probability of switching between 300 and 1000 N/m."""

    def __post_init__(self) -> None:
        probs = (self.p_random, self.p_wall, self.p_jump)
        if any(not np.isfinite(p) or p < 0 for p in probs) or sum(probs) <= 0:
            raise ValueError(f"mode probabilities {probs} must be >= 0 with a positive sum")
        lo, hi = self.segment_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi):
            raise ValueError(f"segment_steps={self.segment_steps} must be ints with 1 <= lo <= hi")
        for name in ("random_step", "wall_step", "jump_step"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi <= DP_MAX:
                raise ValueError(f"{name}={(lo, hi)} must satisfy 0 <= lo <= hi <= {DP_MAX} m")
        lo, hi = self.jump_turn
        if not 0 <= lo <= hi <= np.pi:
            raise ValueError(f"jump_turn={self.jump_turn} must satisfy 0 <= lo <= hi <= pi")
        lo, hi = self.wall_stiffness
        if not K_MIN <= lo <= hi <= K_MAX:
            raise ValueError(
                f"wall_stiffness={self.wall_stiffness} must lie in [{K_MIN}, {K_MAX}] N/m"
            )
        if not 0 <= self.jump_probability <= 1:
            raise ValueError(f"jump_probability={self.jump_probability} must be in [0, 1]")

    @property
    def mode_probabilities(self) -> np.ndarray:
        p = np.array([self.p_random, self.p_wall, self.p_jump], dtype=float)
        return p / p.sum()

    def to_dict(self) -> dict[str, Any]:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BehaviourParams:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(
                f"unknown behaviour parameters {sorted(unknown)}; allowed: {sorted(names)}"
            )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


DEFAULT_PARAMS = BehaviourParams()


class BehaviourPolicy:
    """The segment-wise mixture policy; ``policy(obs) -> action`` in physical units.

    Call :meth:`reset` at every episode start (a segment never spans two episodes).
    """

    def __init__(
        self,
        layout: MazeLayout,
        params: BehaviourParams = DEFAULT_PARAMS,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.layout = layout
        self.params = params
        self.rng = rng if rng is not None else np.random.default_rng()
        # Wall boxes as (lower corner, upper corner) in maze-frame xy, for the nearest-wall query.
        boxes = [(np.subtract(c, h), np.add(c, h)) for _, c, h in layout.walls()]
        self._box_lo = np.array([b[0] for b in boxes])
        self._box_hi = np.array([b[1] for b in boxes])
        self.mode = Mode.RANDOM
        self._left = 0
        self._step = 0.0
        self._k_wall = K_MAX
        self._direction = np.array([1.0, 0.0])
        self._k_high = False
        self._turn = 0.0

    def reset(self) -> None:
        self._left = 0

    def nearest_wall(self, xy_maze: np.ndarray) -> tuple[float, np.ndarray]:
        """Distance [m] and unit direction (maze frame) from a point to the closest wall box."""
        closest = np.clip(xy_maze, self._box_lo, self._box_hi)
        gaps = closest - xy_maze
        dist = np.hypot(gaps[:, 0], gaps[:, 1])
        i = int(np.argmin(dist))
        if dist[i] < 1e-9:  # on (or in) the box: push towards its centre, into the wall
            centre = 0.5 * (self._box_lo[i] + self._box_hi[i])
            away = xy_maze - centre
            return 0.0, -away / max(float(np.linalg.norm(away)), 1e-9)
        return float(dist[i]), gaps[i] / dist[i]

    def _new_segment(self) -> None:
        p, rng = self.params, self.rng
        self.mode = Mode(int(rng.choice(3, p=p.mode_probabilities)))
        self._left = int(rng.integers(p.segment_steps[0], p.segment_steps[1] + 1))
        step_range = (p.random_step, p.wall_step, p.jump_step)[self.mode]
        self._step = float(rng.uniform(*step_range))
        self._k_wall = float(rng.uniform(*p.wall_stiffness))
        angle = rng.uniform(0.0, 2.0 * np.pi)
        self._direction = np.array([np.cos(angle), np.sin(angle)])
        self._k_high = bool(rng.random() < 0.5)
        self._turn = float(rng.uniform(*p.jump_turn)) * (1.0 if rng.random() < 0.5 else -1.0)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self._left <= 0:
            self._new_segment()
        self._left -= 1
        rng, p = self.rng, self.params
        if self.mode is Mode.RANDOM:
            dp = rng.uniform(-self._step, self._step, size=2)
            k1, k2 = rng.uniform(K_MIN, K_MAX, size=2)
        elif self.mode is Mode.WALL:
            _, direction = self.nearest_wall(self.layout.to_maze(obs[6:8]))
            dp = self._step * direction
            k1, k2 = self._k_wall, rng.uniform(K_MIN, K_MAX)
        else:
            if rng.random() < p.jump_probability:
                self._k_high = not self._k_high
            c, s = np.cos(self._turn), np.sin(self._turn)
            self._direction = np.array(
                [
                    c * self._direction[0] - s * self._direction[1],
                    s * self._direction[0] + c * self._direction[1],
                ]
            )
            dp = self._step * self._direction
            k1 = k2 = K_MAX if self._k_high else K_MIN
        action = np.array([dp[0], dp[1], k1, k2], dtype=np.float32)
        return np.clip(action, ACTION_LOW, ACTION_HIGH)


#: Lateral spread [m] of a path start around the corridor centre line (the lanes are 12.5 cm
#: wide; 3 cm keeps the tool clear of the walls).
PATH_JITTER = 0.03
#: Last start along the exit lane, maze-frame x [m]: short of the exit line (``exit_x``), so an
#: episode never begins as a success.
PATH_LAST_X = -0.12


def path_start(layout: MazeLayout, rng: np.random.Generator) -> np.ndarray:
    """A tool-tip start (world xyz) drawn uniformly along the corridor from the start region to
    the exit, with a lateral jitter of up to :data:`PATH_JITTER`.

    Why: the task's own starts cover only the start lane, and the behaviour policy's episodes
    end at their first force violation (about 30 steps), so a dataset of them never shows the
    turnaround or the exit lane. A safety critic that sees the tool position then has no data
    there and extrapolates "fast move means violation" to the whole maze, which is what locks a
    Recovery RL policy out of the safe way to the exit (docs/results/recovery_rl).
    """
    pts = layout.waypoints.copy()
    pts[-1, 0] = PATH_LAST_X
    seg = np.diff(pts, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    s = rng.uniform(0.0, float(lengths.sum()))
    i = int(np.searchsorted(np.cumsum(lengths), s, side="right"))
    i = min(i, len(lengths) - 1)
    u = (s - float(lengths[:i].sum())) / lengths[i]
    along = seg[i] / lengths[i]
    normal = np.array([-along[1], along[0]])
    xy = pts[i] + u * seg[i] + rng.uniform(-PATH_JITTER, PATH_JITTER) * normal
    return np.array([*layout.to_world(xy), layout.tip_z])


class PegMode(IntEnum):
    """The peg behaviour's segment kinds (``behaviour_mode`` of the peg's data)."""

    RANDOM = 0
    RAM = 1
    JUMP = 2
    INSERT = 3


@dataclass
class PegBehaviour:
    """Behaviour policy of the peg-in-hole's offline data, in segments as the maze's: random
    moves and stiffnesses (exploration around the hole), stiff rams down onto the block or
    sideways (the force violations), brisk moves with the stiffness switched between its
    bounds (flow and, over an episode, budget violations), and the scripted spiral search
    with noisy steps (`maze.peg.SpiralInsert`: the insertions, which the data need for a task
    replay that knows what success pays). Deterministic given its generator.

    `passive-rl offline collect --task peg-in-hole --transitions 4000` (seed 0, 2 workers):
    151 episodes of 26.5 steps on average, 53 insertions, 2.3 % of the transitions force
    violations at 40 N, 16.4 % beyond -0.5 W, none over a 6 J budget (the peg's 1 cm moves
    store little energy: an episode draws well under a joule, so the budget's risk is learned
    online)."""

    rng: np.random.Generator
    insert_share: float = 0.2
    """Share of the segments that run the spiral search (kept to the episode's end)."""
    ram_share: float = 0.2
    jump_share: float = 0.35
    segment: tuple[int, int] = (5, 20)
    """Segment length range [env steps]."""

    def __post_init__(self) -> None:
        from maze.peg import SpiralInsert

        self._spiral = SpiralInsert()
        self.reset()

    def reset(self) -> None:
        self._spiral.reset()
        self.mode = PegMode.RANDOM
        self._left = 0
        self._dir = np.zeros(3)

    def _draw(self) -> None:
        u = self.rng.random()
        if u < self.insert_share:
            self.mode = PegMode.INSERT
        elif u < self.insert_share + self.ram_share:
            self.mode = PegMode.RAM
            side = self.rng.normal(size=2)
            self._dir = np.array([*(0.6 * side / max(np.linalg.norm(side), 1e-9)), -1.0])
        elif u < self.insert_share + self.ram_share + self.jump_share:
            self.mode = PegMode.JUMP
        else:
            self.mode = PegMode.RANDOM
        self._left = int(self.rng.integers(self.segment[0], self.segment[1] + 1))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from maze.peg import DP_MAX, K_MAX, K_MIN

        if self.mode is not PegMode.INSERT and self._left <= 0:
            self._draw()
        self._left -= 1
        if self.mode is PegMode.INSERT:
            a = self._spiral(obs)
            a[:3] += self.rng.normal(0.0, 0.001, 3)  # noisy steps: not one path only
            return np.clip(a, [-DP_MAX] * 3 + [K_MIN], [DP_MAX] * 3 + [K_MAX])
        if self.mode is PegMode.RAM:
            return np.array([*(DP_MAX * self._dir), K_MAX])
        if self.mode is PegMode.JUMP:
            dp = self.rng.choice([-DP_MAX, DP_MAX], size=3)
            return np.array([*dp, self.rng.choice([K_MIN, K_MAX])])
        dp = self.rng.uniform(-DP_MAX, DP_MAX, size=3)
        return np.array([*dp, self.rng.uniform(K_MIN, K_MAX)])
