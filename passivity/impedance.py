"""Cartesian variable impedance law of docs/design/CONTROL.md (NumPy only).

The per-action part (motion frame, stiffness and damping matrices) is computed once per policy
decision by :func:`impedance_gains`; the per-tick part (:class:`ImpedanceController`) then needs
only a few small matrix-vector products, so it stays cheap at 1 kHz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Damping ratio of the modal damping rule.
XI = 0.707
#: Translational stiffness along world z [N/m] (not chosen by the policy).
KZ = 750.0
#: Rotational stiffness diag(K_r) [Nm/rad] in the world frame; yaw is free.
K_ROT = (100.0, 100.0, 0.0)
#: Damping [Nms/rad] on a rotational axis of zero stiffness, for numerical sanity only (a
#: zero-stiffness axis would otherwise get no damping at all from the modal rule).
D_ROT_FREE = 0.5
#: Below this planar displacement [m] the motion direction is undefined: keep the last frame.
MIN_DISPLACEMENT = 1e-6


def motion_frame(dp_xy: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal motion frame ``R_p = [d, z x d, z]`` (columns) for a planar displacement.

    ``d`` is the normalised commanded displacement. The paper builds ``R_p`` from the raw
    displacement; docs/design/CONTROL.md requires it orthonormal, so the displacement is
    normalised here.
    When the displacement is (near) zero the previous frame is kept (identity if none).
    """
    dx, dy = float(dp_xy[0]), float(dp_xy[1])
    n = (dx * dx + dy * dy) ** 0.5
    if n < MIN_DISPLACEMENT:
        return np.eye(3) if previous is None else previous
    c, s = dx / n, dy / n
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ImpedanceGains:
    """Stiffness and damping of one policy decision, in the world frame."""

    k_trans: np.ndarray
    """K_t = R_p diag(k1, k2, kz) R_p^T [N/m], 3x3 symmetric positive definite."""
    d_trans: np.ndarray
    """D_t = R_p diag(2 xi sqrt(k)) R_p^T [Ns/m], 3x3 symmetric positive definite."""
    k_rot: np.ndarray = field(default_factory=lambda: np.diag(K_ROT))
    """K_r [Nm/rad], world frame."""
    d_rot: np.ndarray = field(
        default_factory=lambda: np.diag([2 * XI * k**0.5 if k > 0 else D_ROT_FREE for k in K_ROT])
    )
    """Rotational damping [Nms/rad] from K_r by the same modal rule."""
    frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    """The motion frame R_p the gains were built in."""
    k_action: tuple[float, float, float] = (0.0, 0.0, KZ)
    """(k1, k2, kz) in the motion frame."""


def impedance_gains(
    k1: float, k2: float, frame: np.ndarray, kz: float = KZ, xi: float = XI
) -> ImpedanceGains:
    """Motion-aligned stiffness and modal damping (no eigen-solver needed: ``R_p`` holds the
    eigenvectors of ``K_t``)."""
    ka = np.array([k1, k2, kz], dtype=float)
    if not np.all(np.isfinite(ka)) or np.any(ka < 0):
        raise ValueError(f"stiffness (k1, k2, kz)={tuple(ka)} must be finite and >= 0")
    k_trans = (frame * ka) @ frame.T
    d_trans = (frame * (2.0 * xi * np.sqrt(ka))) @ frame.T
    return ImpedanceGains(k_trans=k_trans, d_trans=d_trans, frame=frame, k_action=(k1, k2, kz))


def orientation_error(rot_des: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of ``R_d R^T`` (world frame): the rotation that takes R to R_d."""
    r = rot_des @ rot.T
    cos = np.clip((r[0, 0] + r[1, 1] + r[2, 2] - 1.0) * 0.5, -1.0, 1.0)
    angle = float(np.arccos(cos))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * v
    s = np.sin(angle)
    if s < 1e-6:  # near pi: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) * 0.5, 0.0))
        i = int(np.argmax(axis))
        axis = (r[:, i] + r[i, :]) * 0.5 / max(axis[i], 1e-12)
        axis[i] = axis[i] if axis[i] != 0 else 1.0
        return angle * axis / np.linalg.norm(axis)
    return (angle / (2.0 * s)) * v


def small_orientation_error(rot_des: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """First-order orientation error ``vee(skew(R_d R^T))``; equal to :func:`orientation_error`
    up to O(angle^3), cheaper per tick. Used where the tool is held near its setpoint."""
    r = rot_des @ rot.T
    return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


class ImpedanceController:
    """Cartesian impedance torque ``tau = J^T (alpha w_K - alpha_f D eta) + tau_null``.

    Quasi-static (no Coriolis term) and gravity-compensated by the plant, so the impedance spring
    is the only energy source. The null-space term ``-d_null N qdot`` with the symmetric
    projector-like ``N = I - J^T (J J^T + lambda I)^-1 J`` is dissipative (``qdot^T N qdot >= 0``).
    The reference (readable) form is :meth:`torque`; the env's tick loop inlines the same law.
    """

    def __init__(self, n_joints: int = 7, d_null: float = 2.0, reg: float = 1e-4) -> None:
        self.n = n_joints
        self.d_null = d_null
        self.reg = reg
        self._reg_eye = reg * np.eye(6)
        self.wrench = np.zeros(6)

    # Kept for tests and the 1 kHz process: the same law in plain steps.

    def spring_wrench(
        self,
        gains: ImpedanceGains,
        x_des: np.ndarray,
        x: np.ndarray,
        rot_err: np.ndarray,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Elastic wrench ``w_K = [K_t (x_d - x); K_r e_R]`` (coupling K_c = 0)."""
        w = self.wrench if out is None else out
        w[:3] = gains.k_trans @ (x_des - x)
        w[3:] = gains.k_rot @ rot_err
        return w

    def damping_wrench(self, gains: ImpedanceGains, twist: np.ndarray) -> np.ndarray:
        """``D eta`` with the block-diagonal Cartesian damping."""
        return np.concatenate((gains.d_trans @ twist[:3], gains.d_rot @ twist[3:]))

    def null_damping(self, jac: np.ndarray) -> np.ndarray:
        """Null-space damping matrix ``d_null N`` with ``N = I - J^T (J J^T + lambda I)^-1 J``.

        ``N`` is symmetric with eigenvalues in [0, 1], so ``tau_null = -d_null N qdot`` is
        dissipative for *any* Jacobian it was built from: it may be refreshed once per policy
        decision instead of every tick without losing passivity.
        """
        n = jac.shape[1]
        if self.d_null == 0.0:
            return np.zeros((n, n))
        proj = np.eye(n) - jac.T @ np.linalg.solve(jac @ jac.T + self._reg_eye, jac)
        proj = 0.5 * (proj + proj.T)
        return self.d_null * proj

    def torque(
        self,
        jac: np.ndarray,
        qvel: np.ndarray,
        twist: np.ndarray,
        spring: np.ndarray,
        gains: ImpedanceGains,
        alpha: float = 1.0,
        alpha_damp: float = 1.0,
    ) -> np.ndarray:
        """Joint torque of the impedance law for a given spring wrench and scales."""
        w = alpha * spring - alpha_damp * self.damping_wrench(gains, twist)
        return jac.T @ w - self.null_damping(jac) @ qvel
