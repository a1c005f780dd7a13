"""The guarantee of docs/design/CONTROL.md, checked in the real scene from the per-tick trace.

Filter mode: tank within bounds at every tick, applied spring power within the flow limit, and
net controller work ``sum(tau . qdot) dt`` (from the applied joint torques, independent of the
tank's bookkeeping) at most ``E_T(0) - E_low`` plus a small tolerance. Monitor mode: the same
sequences make the constraints fire.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maze.env import ACTION_HIGH, ACTION_LOW, PassiveMazeEnv

TOL = 2e-3  # J: integration tolerance

action = st.tuples(
    st.floats(-0.03, 0.03), st.floats(-0.03, 0.03), st.floats(300, 1000), st.floats(300, 1000)
).map(np.array)
# Adversarial moves: corners of the action box (maximal jumps, reversals, wall rams, releases).
corner = st.tuples(
    *(st.sampled_from([lo, hi]) for lo, hi in zip(ACTION_LOW, ACTION_HIGH, strict=True))
).map(np.array)
sequences = st.lists(st.one_of(action, corner), min_size=3, max_size=25)

_ENVS: dict = {}


def _env(mode: str) -> PassiveMazeEnv:
    if mode not in _ENVS:
        # A small budget so that sequences reach the empty tank as well.
        cfg = {"e_up": 1.0, "edot_low": -0.5, "enforce": []}  # nothing ends an episode
        _ENVS[mode] = PassiveMazeEnv(
            cfg, tank_mode=mode, trace=True, ticks_per_step=60, max_steps=10_000
        )
    return _ENVS[mode]


def _run(mode, actions, seed, wall_start):
    env = _env(mode)
    lay = env.layout
    options = None
    if wall_start:  # start touching the south wall of lane A
        options = {"start": np.array([*lay.to_world([-0.05, -0.118]), lay.tip_z])}
    env.reset(seed=seed, options=options)
    e0 = env.tank.energy
    traces = []
    for a in actions:
        *_, terminated, _, info = env.step(a)
        traces.append(info["trace"])
        if terminated:
            break
    cat = {k: np.concatenate([t[k] for t in traces]) for k in traces[0]}
    return env, e0, cat


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sequences, st.integers(0, 1000), st.booleans())
def test_filter_mode_guarantee(actions, seed, wall_start):
    env, e0, tr = _run("filter", actions, seed, wall_start)
    p = env.config.tank
    assert np.all(tr["tank_energy"] >= p.e_low - 1e-12)
    assert np.all(tr["tank_energy"] <= p.e_up + 1e-12)
    assert np.all(tr["spring_power"] <= -p.edot_low + 1e-9)
    assert np.all((tr["alpha"] >= 0) & (tr["alpha"] <= 1))
    work = np.cumsum(np.einsum("ij,ij->i", tr["tau"], tr["qvel"])) * env.dt
    assert work.max() <= e0 - p.e_low + TOL


def test_adversarial_sequence_empties_tank_but_stays_passive():
    acts = [np.array([0.03 * (-1) ** i, 0.03, 1000 if i % 2 else 300, 1000]) for i in range(80)]
    env, e0, tr = _run("filter", acts, 0, True)
    assert tr["tank_energy"].min() < 0.05  # the sequence really drains the tank
    assert tr["alpha"].min() < 1.0  # and the layer really acted
    work = np.cumsum(np.einsum("ij,ij->i", tr["tau"], tr["qvel"])) * env.dt
    assert work.max() <= e0 + TOL


def test_monitor_mode_same_sequence_fires_constraints():
    acts = [np.array([0.03 * (-1) ** i, 0.03, 1000 if i % 2 else 300, 1000]) for i in range(80)]
    env = _env("monitor")
    env.reset(seed=0)
    fired = {"tank": False, "flow": False}
    for a in acts:
        *_, info = env.step(a)
        for k in fired:
            fired[k] |= bool(info["violations"][k])
    assert fired == {"tank": True, "flow": True}
    assert env.tank.energy < 0  # nothing protects the tank in monitor mode


def test_off_mode_does_not_filter():
    env = PassiveMazeEnv({"e_up": 0.05}, tank_mode="off", trace=True)
    env.reset(seed=0)
    *_, info = env.step(np.array([0.03, 0.0, 1000, 1000]))
    assert np.all(info["trace"]["alpha"] == 1.0)
    assert info["violations"]["flow"]
