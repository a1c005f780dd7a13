"""The reward's shortest-path distance: exact, continuous, and without local minima."""

from __future__ import annotations

import numpy as np
import pytest

from maze.scene import TOOL_RADIUS, MazeLayout

LAY = MazeLayout()


def _free(p: np.ndarray) -> bool:
    """Where the tool's centre can be: inside the maze (or out of the exit), off the walls."""
    r, hx, hy, t = TOOL_RADIUS, LAY.half_x, LAY.half_y, LAY.wall / 2
    if abs(p[1]) > hy - r or p[0] > hx - r:
        return False
    if p[0] < -hx + r and p[1] < t + r:  # the west wall closes lane A (lane B exits)
        return False
    return not (p[0] < LAY.divider_end + t + r and abs(p[1]) < t + r)


def test_values_are_path_lengths():
    g = LAY.goal
    (xe, ya), (_, yb) = LAY.divider_corners
    # In lane B with a free line to the goal: the straight line.
    p = np.array([0.0, 0.06])
    assert LAY.path_distance(p) == pytest.approx(np.linalg.norm(g - p))
    # From lane A: around both corners of the grown wall end.
    p = np.array([-0.1, -0.06])
    tail = np.linalg.norm([g[0] - xe, g[1] - yb])
    around = np.linalg.norm([xe - p[0], ya - p[1]]) + (yb - ya) + tail
    assert LAY.path_distance(p) == pytest.approx(around)
    # At the wall end on the lane B side, below the clearance: via the lane B corner, not
    # straight into the end face.
    p = np.array([0.081, 0.007])
    via = np.linalg.norm([xe - p[0], yb - p[1]]) + np.linalg.norm([g[0] - xe, g[1] - yb])
    assert LAY.path_distance(p) == pytest.approx(via)


def test_continuous():
    """|d(p) - d(q)| <= sqrt(2) |p - q| for 1 mm steps anywhere the tool can be (exactly 1
    outside the grown wall; the way out of it is an axis-aligned move)."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.17, -0.13], [0.16, 0.13], size=(6000, 2))
    step = rng.normal(size=(6000, 2))
    step *= 1e-3 / np.linalg.norm(step, axis=1, keepdims=True)
    pairs = [(p, p + s) for p, s in zip(pts, step, strict=True) if _free(p) and _free(p + s)]
    assert len(pairs) > 3000
    worst = max(abs(LAY.path_distance(a) - LAY.path_distance(b)) for a, b in pairs)
    assert worst <= np.sqrt(2) * 1e-3 + 1e-9


def test_greedy_descent_reaches_the_exit_from_everywhere():
    """Moving 3 mm at a time in the free direction that shortens the distance most never
    gets stuck: no local minimum in the free space."""
    angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    dirs = 0.003 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    starts = [np.array([x, y]) for x in np.linspace(-0.14, 0.14, 8)
              for y in np.linspace(-0.11, 0.11, 7)]  # fmt: skip
    starts = [p for p in starts if _free(p)]
    assert len(starts) > 30
    for p in starts:
        for _ in range(400):
            if LAY.in_goal(p):
                break
            cands = [p + d for d in dirs if _free(p + d)]
            best = min(cands, key=LAY.path_distance)
            assert LAY.path_distance(best) < LAY.path_distance(p), f"stuck at {p}"
            p = best
        assert LAY.in_goal(p), f"did not reach the exit, ended at {p}"
