"""The native tick loop equals the Python reference loop, tick by tick."""

import numpy as np
import pytest

from maze.env import PassiveMazeEnv
from maze.native import load_kernel

pytestmark = pytest.mark.skipif(load_kernel() is None, reason="no C compiler for the kernel")

ACTIONS = [
    np.array([0.03, 0.0, 1000, 300]),
    np.array([-0.03, 0.03, 300, 1000]),  # reversal with a stiffness jump
    np.array([0.0, -0.03, 1000, 1000]),
    np.array([0.01, 0.01, 700, 500]),
    np.array([0.03, -0.03, 1000, 1000]),
    np.array([0.0, 0.0, 300, 300]),  # release
] * 4


@pytest.mark.parametrize(
    "config, mode",
    [
        ("agnostic", "monitor"),
        ("eb6-ef5", "filter"),
        ({"e_up": 0.3, "enforce": []}, "filter"),
        ("eb8-ef7", "monitor"),
        # the self-adaptive tank: bounds set per decision, returned energy banked
        ("ad6-ef5", "filter"),
        ({"e_up": 0.3, "enforce": [], "adaptive": {"level_free": 0.01}}, "filter"),
        ("ad8-ef7", "monitor"),
    ],
)
def test_native_equals_python(config, mode):
    envs = [
        PassiveMazeEnv(config, tank_mode=mode, trace=True, native_loop=flag)
        for flag in (False, True)
    ]
    lay = envs[0].layout
    start = np.array([*lay.to_world([-0.05, -0.11]), lay.tip_z])  # next to a wall
    for env in envs:
        env.reset(seed=1, options={"start": start})
    for a in ACTIONS:
        outs = [env.step(a) for env in envs]
        (o0, r0, te0, tr0, i0), (o1, r1, te1, tr1, i1) = outs
        np.testing.assert_allclose(o0, o1, atol=1e-6)
        assert r0 == pytest.approx(r1, abs=1e-6) and (te0, tr0) == (te1, tr1)
        assert i0["violations"] == i1["violations"] and i0["ticks"] == i1["ticks"]
        np.testing.assert_allclose(i0["stiffness"], i1["stiffness"])
        for key in i0["trace"]:
            np.testing.assert_allclose(i0["trace"][key], i1["trace"][key], atol=1e-6, rtol=1e-6)
        for key in ("tank_energy", "tank_working", "tank_reserve", "tank_level"):
            assert i0[key] == pytest.approx(i1[key], abs=1e-9), key
        assert i0["tank_flow_limit"] == pytest.approx(i1["tank_flow_limit"], abs=1e-9)
        t0, t1 = envs[0].tank.last, envs[1].tank.last
        assert (t0.hold, t0.budget_violation, t0.flow_violation, t0.intervened) == (
            t1.hold,
            t1.budget_violation,
            t1.flow_violation,
            t1.intervened,
        )
        assert t0.alpha == pytest.approx(t1.alpha, abs=1e-6)
        assert t0.flow == pytest.approx(t1.flow, abs=1e-6)
        if te0:
            break


def test_native_loop_true_builds():
    env = PassiveMazeEnv(native_loop=True)
    assert env.native
    assert not PassiveMazeEnv(native_loop=False).native
