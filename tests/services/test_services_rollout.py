"""``passive-rl rollout``: the energy used is drawn from the outer budget, fixed or adaptive."""

import gymnasium as gym
import pytest

import maze
from services.cli import main


def _rows(out: str) -> list[dict[str, str]]:
    lines = out.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("ep "))
    rows = []
    for ln in lines[start + 1 :]:
        if ln.startswith("success"):
            break
        f = ln.split()
        rows.append({"ep": f[0], "steps": f[1], "used": f[4], "end": f[5]})
    return rows


def _expected(config: str, seed: int, steps: int) -> tuple[float, float, float]:
    """(energy used from the budget, the same from the working tank, budget left) of the
    random policy's episode, replayed here from ``info``."""
    env = gym.make(maze.ENV_ID, config=config, tank_mode="filter", max_steps=steps)
    env.action_space.seed(seed)
    _, info = env.reset(seed=seed)
    base = env.unwrapped
    left, used, used_working = info["tank_energy"], 0.0, 0.0
    while True:
        working = base.tank.energy
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        used += max(left - info["tank_energy"], 0.0)
        used_working += max(working - info["tank_energy"], 0.0)
        left = info["tank_energy"]
        if terminated or truncated:
            break
    env.close()
    return used, used_working, left


@pytest.mark.parametrize("config", ["ad8-ef7", "eb8-ef7"])
def test_energy_used_is_drawn_from_the_outer_budget(config, capsys):
    argv = ["rollout", "--config", config, "--episodes", "1", "--max-steps", "12"]
    assert main([*argv, "--policy", "random", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    (row,) = _rows(out)
    used, used_working, left = _expected(config, 1, 12)
    assert used > 0.05  # the random actions drain the budget
    assert float(row["used"]) == pytest.approx(used, abs=1e-3)
    assert float(row["end"]) == pytest.approx(left, abs=1e-3)
    if config.startswith("ad"):
        # The working tank holds only the decision's level (20 mJ in free space): measured
        # from it, the energy used would come out about zero.
        assert "adaptive: level 0.2 J" in out
        assert abs(used_working - used) > 0.05
    else:
        assert used_working == pytest.approx(used, abs=1e-12)  # unchanged for a fixed tank
        assert "adaptive" not in out


def test_rollout_of_the_peg_task_inserts(capsys):
    assert main(["rollout", "--task", "peg-in-hole", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("PassivePegInHole-v0  config=eb6-ef5  tank_mode=filter")
    assert out.rstrip().endswith("success 3/3")
    assert len(_rows(out)) == 3
    with pytest.raises(SystemExit):
        main(["rollout", "--task", "cube"])
