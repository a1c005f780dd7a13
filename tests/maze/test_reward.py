"""`maze.reward.compute_reward`: one reward for env steps (floats) and tables (arrays)."""

from __future__ import annotations

import numpy as np
import pytest

from maze.env import PassiveMazeEnv
from maze.reward import R_COL, R_GOAL, R_POS, REWARDS, compute_reward


def _table(n: int = 400, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "distance": rng.uniform(0.0, 0.6, n),
        "last_distance": rng.uniform(0.0, 0.6, n),
        "force": rng.random(n) < 0.3,
        "success": rng.random(n) < 0.3,
        "drawn": np.maximum(rng.normal(0.02, 0.05, n), 0.0),
        "flow_ratio": rng.uniform(0.0, 1.5, n),
    }


@pytest.mark.parametrize("kind", REWARDS)
@pytest.mark.parametrize(("energy_cost", "flow_cost"), [(0.0, 0.0), (25.0, 0.0), (25.0, 40.0)])
def test_a_table_is_paid_as_its_steps_one_by_one(kind, energy_cost, flow_cost):
    """Arrays and floats go through the same sums: each row of a table (offline relabelling)
    gets exactly the reward of the same step in the env, bit for bit."""
    t = _table()
    table = compute_reward(kind, t["distance"], t["last_distance"], t["force"], t["success"],
                           t["drawn"], energy_cost, t["flow_ratio"], flow_cost)  # fmt: skip
    for i in range(len(t["distance"])):
        step = compute_reward(
            kind, float(t["distance"][i]), float(t["last_distance"][i]), bool(t["force"][i]),
            bool(t["success"][i]), float(t["drawn"][i]), energy_cost,
            float(t["flow_ratio"][i]), flow_cost,
        )  # fmt: skip
        for key, value in step.items():
            assert np.float64(value).tobytes() == table[key][i].tobytes(), (key, i)


def test_the_parts_and_their_sum():
    parts = compute_reward("progress", 0.30, 0.32, True, True, 0.5, 10.0)
    assert parts["reward_progress"] == pytest.approx(-R_POS * 0.02)
    assert (parts["reward_collision"], parts["reward_goal"]) == (R_COL, R_GOAL)
    assert parts["reward_energy"] == -5.0
    assert parts["reward"] == pytest.approx(8.0 + R_COL + R_GOAL - 5.0)
    dist = compute_reward("distance", 0.30, None, False, False, 0.5, 0.0)
    assert set(dist) == {"reward", "reward_distance", "reward_collision", "reward_goal",
                         "reward_energy", "reward_flow"}  # fmt: skip
    assert dist["reward"] == dist["reward_distance"] == R_POS * 0.30  # no energy cost
    with pytest.raises(ValueError, match="distance before the step"):
        compute_reward("progress", 0.3, None, False, False, 0.0, 0.0)
    with pytest.raises(ValueError, match="reward='speed' is not one of"):
        compute_reward("speed", 0.3, 0.3, False, False, 0.0, 0.0)  # type: ignore[arg-type]


def test_the_env_reports_the_parts_of_its_reward():
    env = PassiveMazeEnv("eb8", reward="progress", energy_cost=25.0)
    _, info = env.reset(seed=1)
    last = info["distance"]
    for action in ([0.03, 0.0, 1000, 1000], [0.0, 0.02, 600, 300]):
        _, reward, *_, info = env.step(np.array(action))
        expected = compute_reward("progress", info["distance"], last, info["violations"]["force"],
                                  info["success"], info["energy_drawn"], 25.0)  # fmt: skip
        assert reward == expected.pop("reward")
        assert {k: info[k] for k in expected} == expected
        last = info["distance"]


def test_the_flow_cost_ramps_from_half_the_limit():
    def flow(ratio: float) -> float:
        return compute_reward("progress", 0.3, 0.3, False, False, 0.0, 0.0, ratio, 40.0)[
            "reward_flow"
        ]

    assert flow(0.0) == flow(0.5) == 0.0
    assert flow(0.75) == pytest.approx(-20.0) and flow(1.0) == pytest.approx(-40.0)
    assert flow(1.5) == pytest.approx(-80.0)  # on beyond the limit
    off = compute_reward("progress", 0.3, 0.3, False, False, 0.0, 0.0, np.nan, 0.0)
    assert off["reward"] == 0.0  # a ratio the data lack cannot reach the total at cost 0


def test_the_env_pays_the_flow_cost_only_where_the_flow_limit_is_enforced():
    """A stiff command far from the tip drains fast: eb8-ef7 pays for it, eb8 does not."""
    paid = {}
    for config in ("eb8-ef7", "eb8"):
        env = PassiveMazeEnv(config, reward="progress", flow_cost=40.0)
        env.reset(seed=1)
        *_, info = env.step(np.array([0.03, 0.03, 1000, 1000]))
        ratio = -info["tank_flow_min"] / -info["tank_flow_limit"]
        expected = 0.0 if config == "eb8" else -40.0 * max(ratio - 0.5, 0.0) / 0.5
        assert info["reward_flow"] == pytest.approx(expected)
        paid[config] = info["reward_flow"]
    assert paid["eb8-ef7"] < 0.0 == paid["eb8"]
    with pytest.raises(ValueError, match=r"flow_cost=-1\.0 must be a finite reward >= 0"):
        PassiveMazeEnv("eb8-ef7", flow_cost=-1.0)
