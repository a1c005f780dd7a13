"""A scripted wall-following controller: the reference that shows the maze is solvable.

It knows the corridor's centre line (not the spheres) and steers towards a carrot point a few
centimetres ahead on it; when the F/T sensor feels a wall or a sphere it steps away along the
contact force and softens the stiffness along the motion, so it follows walls by touch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maze.scene import MazeLayout


@dataclass
class WallFollower:
    """Scripted policy in physical action units (dp_x, dp_y, k1, k2)."""

    layout: MazeLayout
    step: float = 0.015
    """Commanded displacement per decision [m]."""
    lookahead: float = 0.04
    """Carrot distance ahead on the centre line [m]."""
    k_free: float = 450.0
    """Stiffness along the motion in free space [N/m]."""
    k_contact: float = 320.0
    """Stiffness along the motion while in contact [N/m]."""
    k_side: float = 300.0
    """Stiffness orthogonal to the motion [N/m]."""
    contact_force: float = 4.0
    """Planar force that counts as touching [N]."""
    push_off: float = 0.006
    """Step away from a touched surface [m]."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        lay = self.layout
        p = lay.to_maze(obs[6:8])
        carrot = self._carrot(p)
        direction = carrot - p
        n = np.linalg.norm(direction)
        dp = self.step * direction / n if n > 1e-9 else np.zeros(2)
        f = np.asarray(obs[:2], dtype=float)
        fn = np.linalg.norm(f)
        k1 = self.k_free
        if fn > self.contact_force:
            # The external force on the tool points away from what it touches.
            dp = dp + self.push_off * f / fn
            k1 = self.k_contact
        return np.array([dp[0], dp[1], k1, self.k_side])

    def _carrot(self, p: np.ndarray) -> np.ndarray:
        lay = self.layout
        wp = lay.waypoints
        # Legs the point can be on (the centre wall separates lanes A and B).
        if p[0] > lay.divider_end:
            legs = (0, 1, 2) if p[1] < 0 else (1, 2)
        else:
            legs = (0,) if p[1] < 0 else (2,)
        best = None
        for leg in legs:
            a, b = wp[leg], wp[leg + 1]
            seg = b - a
            length = float(np.linalg.norm(seg))
            s = float(np.clip(np.dot(p - a, seg) / length, 0.0, length))
            gap = float(np.linalg.norm(a + seg / length * s - p))
            if best is None or gap < best[0] - 1e-9:
                best = (gap, leg, s)
        _, leg, s = best
        a, b = wp[leg], wp[leg + 1]
        seg = b - a
        length = float(np.linalg.norm(seg))
        s += self.lookahead
        while s > length and leg < len(wp) - 2:
            s -= length
            leg += 1
            a, b = wp[leg], wp[leg + 1]
            seg = b - a
            length = np.linalg.norm(seg)
        return a + seg / length * min(s, length)
