"""The 2 x 2 of training constraint and reward shaping (`training.shaping`), from efficiency
tables as `evaluate efficiency` writes them (one older, without the energy-cost column)."""

from __future__ import annotations

import json

import pytest

from training.eval_files import write_csv
from training.shaping import design, effects, shaping_markdown

COLS = ("learner", "config", "seed", "budget", "flow", "energy_cost", "episodes",
        "energy_per_m", "commanded_power_w", "time_to_exit_s")  # fmt: skip


def _rows(config, cost, power, seeds=4):
    # The seeds spread a little; the energy per metre follows the power.
    return [
        {"learner": "recovery-rl", "config": config, "seed": s, "budget": 6, "flow": -0.5,
         "energy_cost": cost, "episodes": 100, "commanded_power_w": power + 0.02 * s,
         "energy_per_m": 2 * power + 0.01 * s, "time_to_exit_s": 4.0 + 0.01 * s}
        for s in range(seeds)
    ]  # fmt: skip


def _tables(tmp_path):
    old, new = tmp_path / "efficiency", tmp_path / "shaping"
    old.mkdir(parents=True)
    new.mkdir(parents=True)
    # The breadth's table: the defaults (agnostic 0, eb8 25 per J), no energy_cost column.
    defaults = _rows("agnostic", "", 3.0) + _rows("eb8", "", 2.0)
    write_csv(old / "efficiency_runs.csv", [c for c in COLS if c != "energy_cost"], defaults)
    # The swapped trainings: agnostic with eb8's cost, eb8 without it.
    write_csv(
        new / "efficiency_runs.csv", COLS, _rows("agnostic", 25.0, 2.0) + _rows("eb8", 0, 3.0)
    )
    return [old, new]


def test_the_shaping_not_the_constraint_lowers_the_power_here(tmp_path):
    from training.shaping import read_cells

    rows = read_cells(_tables(tmp_path))
    assert design(rows) == ("eb8", 25.0)
    got = {(e["figure"], e["effect"]): e for e in effects(rows)}
    shaping = got[("commanded_power_w", "shaping (energy cost - none)")]
    assert shaping["interval"].point == pytest.approx(-1.0) and shaping["words"] == "lowers"
    constraint = got[("commanded_power_w", "constraint (aware - agnostic)")]
    assert constraint["interval"].point == pytest.approx(0.0, abs=1e-9)
    assert constraint["words"] == "inconclusive"
    text = "\n".join(shaping_markdown(_tables(tmp_path / "again")))
    assert "| 6 | -0.5 | commanded power [W] | 3.03 [" in text  # agnostic, energy cost 0
    assert "agnostic, energy cost 25" in text
    assert "| commanded power [W] | shaping (energy cost - none) | -1 " in text
    assert "| lowers |" in text


def test_missing_cells_are_named(tmp_path):
    d = tmp_path / "one"
    d.mkdir()
    write_csv(d / "efficiency_runs.csv", COLS, _rows("agnostic", 0, 3.0) + _rows("eb8", 25, 2.0))
    text = "\n".join(shaping_markdown([d]))
    assert "the efficiency runs given hold [('agnostic', 0.0), ('eb8', 25.0)]" in text


def test_the_efficiency_experiment_keeps_two_trainings_of_a_config_apart(tmp_path):
    from training.efficiency import Setting, efficiency
    from training.eval_runs import Run, find_runs

    for seed, cost in ((0, 0.0), (1, 25.0)):
        meta = tmp_path / "agnostic" / f"seed{seed}" / "checkpoint" / "meta.json"
        meta.parent.mkdir(parents=True)
        meta.write_text(json.dumps({"extra": {"run": {"env_config": "agnostic", "seed": seed,
                                                      "energy_cost": cost}}}))  # fmt: skip
    runs = find_runs(tmp_path)
    assert [r.energy_cost for r in runs] == [0.0, 25.0]
    with pytest.raises(ValueError, match=r"runs of \['agnostic'\] were trained with different"):
        efficiency(runs, tmp_path / "out", 1, [Setting(6.0, -0.5)], local=True)
    assert Run("eb8", 0, tmp_path).energy_cost is None  # an older run: not recorded


def test_claim_3_quotes_what_each_factor_alone_does(tmp_path):
    from training.report_claims import claim_aware_drain
    from training.shaping import read_cells

    claims = [
        {"config": "eb8", "metric": "commanded_power_w", "budget": "6", "flow": "-0.5",
         "verdict": "holds", "p_ci_low": "0.9"},
    ]  # fmt: skip
    data = {"efficiency_claims": claims, "shaping_effects": effects(read_cells(_tables(tmp_path)))}
    verdict, text = claim_aware_drain(data)
    assert verdict == "holds"
    # In these tables the power follows the energy cost alone (see the test above).
    assert "the training constraint alone lowers the commanded power in 0 of 1 settings" in text
    assert "the energy cost in the reward in 1 of 1" in text
    _, without = claim_aware_drain({"efficiency_claims": claims})
    assert "2 x 2" not in without
