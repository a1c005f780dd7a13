"""The impedance law: motion-aligned stiffness, modal damping, zero torque at rest."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from passivity import ImpedanceController, impedance_gains, motion_frame, orientation_error
from passivity.impedance import small_orientation_error


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(300, 1000), st.floats(300, 1000))
def test_k1_acts_along_motion_and_damping_is_spd(dx, dy, k1, k2):
    if np.hypot(dx, dy) < 1e-4:
        return
    frame = motion_frame(np.array([dx, dy]))
    g = impedance_gains(k1, k2, frame)
    d = np.array([dx, dy, 0.0]) / np.hypot(dx, dy)
    np.testing.assert_allclose(g.k_trans @ d, k1 * d, atol=1e-9)  # eigenvector, eigenvalue k1
    perp = np.cross([0, 0, 1.0], d)
    np.testing.assert_allclose(g.k_trans @ perp, k2 * perp, atol=1e-9)
    np.testing.assert_allclose(g.k_trans @ [0, 0, 1.0], [0, 0, 750.0], atol=1e-9)
    for mat in (g.d_trans, g.d_rot):
        np.testing.assert_allclose(mat, mat.T, atol=1e-12)
        assert np.linalg.eigvalsh(mat).min() > 0
    # Modal rule: along the motion D = 2 xi sqrt(k1).
    assert d @ g.d_trans @ d == pytest.approx(2 * 0.707 * np.sqrt(k1))


def test_motion_frame_is_orthonormal_and_kept_on_zero_motion():
    frame = motion_frame(np.array([0.02, -0.01]))
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
    assert motion_frame(np.zeros(2), previous=frame) is frame


def test_zero_torque_at_rest_on_setpoint():
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(6, 7))
    ctrl = ImpedanceController()
    g = impedance_gains(500.0, 700.0, motion_frame(np.array([1.0, 1.0])))
    x = np.array([0.5, 0.0, 0.2])
    rot = np.eye(3)
    spring = ctrl.spring_wrench(g, x, x, orientation_error(rot, rot))
    tau = ctrl.torque(jac, np.zeros(7), np.zeros(6), spring, g)
    np.testing.assert_allclose(tau, 0.0, atol=1e-12)


def test_null_space_term_is_dissipative_and_in_null_space():
    rng = np.random.default_rng(1)
    ctrl = ImpedanceController(d_null=3.0)
    for _ in range(50):
        jac = rng.normal(size=(6, 7))
        nd = ctrl.null_damping(jac)
        qdot = rng.normal(size=7)
        assert qdot @ nd @ qdot >= -1e-12
        # What it does is (almost) invisible at the tool: J N ~ 0.
        assert np.abs(jac @ nd).max() < 1e-2


def test_orientation_error_matches_small_angle_form():
    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    e = orientation_error(rz(0.3), np.eye(3))
    np.testing.assert_allclose(e, [0, 0, 0.3], atol=1e-12)
    np.testing.assert_allclose(
        small_orientation_error(rz(0.01), np.eye(3)), [0, 0, 0.01], atol=1e-6
    )


def test_negative_stiffness_refused():
    with pytest.raises(ValueError, match="stiffness"):
        impedance_gains(-1.0, 300.0, np.eye(3))
