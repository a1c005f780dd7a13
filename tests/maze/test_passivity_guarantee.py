"""The guarantee of docs/design/CONTROL.md, checked in the real scene from the per-tick trace,
on every task (the maze and the peg-in-hole share the controller, tank and layer).

Filter mode: tank within bounds at every tick, applied spring power within the flow limit, and
net controller work ``sum(tau . qdot) dt`` (from the applied joint torques, independent of the
tank's bookkeeping) at most ``E_T(0) - E_low`` plus a small tolerance, for random and
corner-of-the-box action sequences and for each task's own adversarial sequence. Monitor mode:
the adversarial sequences make the constraints fire.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maze.env import PassiveMazeEnv
from maze.tasks import task

TOL = 2e-3  # J: integration tolerance
TASKS = ("maze", "peg-in-hole")
#: A small budget per task, so that sequences reach the empty tank as well.
BUDGET = {"maze": 1.0, "peg-in-hole": 0.3}


def _zigzag() -> list[np.ndarray]:
    """The maze's: reversals across the lane into the wall, stiff and soft in turn."""
    return [np.array([0.03 * (-1) ** i, 0.03, 1000 if i % 2 else 300, 1000]) for i in range(80)]


def _ram() -> list[np.ndarray]:
    """The peg's: down into the block and back, stiff and soft in turn (jams the peg)."""
    return [
        np.array([0.01 * (-1) ** i, 0.01 * (-1) ** (i // 2), -0.01 if i % 3 else 0.01,
                  1000.0 if i % 2 else 300.0])
        for i in range(60)
    ]  # fmt: skip


ADVERSARIAL = {"maze": _zigzag, "peg-in-hole": _ram}


def _sequences(name: str) -> st.SearchStrategy:
    low, high = task(name).action_bounds()
    inside = st.tuples(*(st.floats(lo, hi) for lo, hi in zip(low, high, strict=True)))
    # Corners of the action box: maximal jumps, reversals, rams, releases.
    corner = st.tuples(*(st.sampled_from([lo, hi]) for lo, hi in zip(low, high, strict=True)))
    return st.lists(st.one_of(inside, corner).map(np.array), min_size=3, max_size=25)


_ENVS: dict = {}


def _env(name: str, mode: str):
    if (name, mode) not in _ENVS:
        cfg = {"e_up": BUDGET[name], "edot_low": -0.5, "enforce": []}  # nothing ends an episode
        _ENVS[name, mode] = task(name).make_env(
            config=cfg, tank_mode=mode, trace=True, ticks_per_step=60, max_steps=10_000
        )
    return _ENVS[name, mode]


def _run(name, mode, actions, seed, wall_start=False):
    env = _env(name, mode)
    options = None
    if wall_start and name == "maze":  # start touching the south wall of lane A
        lay = env.layout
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


def _assert_passive(env, e0, tr):
    p = env.config.tank
    assert np.all(tr["tank_energy"] >= p.e_low - 1e-12)
    assert np.all(tr["tank_energy"] <= p.e_up + 1e-12)
    assert np.all(tr["spring_power"] <= -p.edot_low + 1e-9)
    assert np.all((tr["alpha"] >= 0) & (tr["alpha"] <= 1))
    work = np.cumsum(np.einsum("ij,ij->i", tr["tau"], tr["qvel"])) * env.dt
    assert work.max() <= e0 - p.e_low + TOL


_HYPOTHESIS = settings(max_examples=35, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_HYPOTHESIS
@given(_sequences("maze"), st.integers(0, 1000), st.booleans())
def test_filter_mode_guarantee_on_the_maze(actions, seed, wall_start):
    _assert_passive(*_run("maze", "filter", actions, seed, wall_start))


@_HYPOTHESIS
@given(_sequences("peg-in-hole"), st.integers(0, 1000))
def test_filter_mode_guarantee_on_the_peg(actions, seed):
    _assert_passive(*_run("peg-in-hole", "filter", actions, seed))


@pytest.mark.parametrize("name", TASKS)
def test_adversarial_sequence_empties_tank_but_stays_passive(name):
    env, e0, tr = _run(name, "filter", ADVERSARIAL[name](), 0, wall_start=True)
    assert tr["tank_energy"].min() < 0.05  # the sequence really drains the tank
    assert tr["alpha"].min() < 1.0  # and the layer really acted
    _assert_passive(env, e0, tr)


@pytest.mark.parametrize("name", TASKS)
def test_monitor_mode_same_sequence_fires_constraints(name):
    env = _env(name, "monitor")
    env.reset(seed=0)
    fired = {"tank": False, "flow": False}
    for a in ADVERSARIAL[name]():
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
