"""The efficiency experiment (`training.efficiency`, ``passive-rl evaluate efficiency``): the
settings grid and its errors, the per-seed figures, and a real run behind the layer on tiny
untrained checkpoints, through the command line."""

from __future__ import annotations

import csv
import math

import pytest

from services import cli
from training.efficiency import NO_FLOW_LIMIT_W, Setting, compare_to_baseline, run_figures


def test_setting_grid_and_its_errors() -> None:
    grid = Setting.grid("6,10", "-0.5,none")
    assert grid == [Setting(6, -0.5), Setting(6, None), Setting(10, -0.5), Setting(10, None)]
    assert Setting(6, None).env_config["edot_low"] == NO_FLOW_LIMIT_W
    assert Setting(6, -1).env_config["edot_low"] == -1 and Setting(6, -1).flow_label == "-1"
    with pytest.raises(ValueError, match=r"--flows: 0.5 is not a flow limit"):
        Setting.grid("6", "0.5")
    with pytest.raises(ValueError, match=r"--budgets: -6 is not a budget"):
        Setting.grid("-6", "none")
    with pytest.raises(ValueError, match=r"--flows='x'"):
        Setting.grid("6", "x")


def _rec(success: bool, energy: float, progress: float, duration: float, share: float) -> dict:
    return {"success": success, "energy_used": energy, "progress_m": progress,
            "duration_s": duration, "filtered_share": share,
            "commanded_power_w": 2 * energy / duration}  # fmt: skip


def test_run_figures() -> None:
    recs = [_rec(True, 2.0, 0.5, 4.0, 0.5), _rec(False, 1.0, 0.25, 2.0, 1.0)]
    f = run_figures(recs)
    assert f["energy_per_m"] == pytest.approx(3.0 / 0.75)
    assert f["energy_per_success"] == 2.0 and f["time_to_exit_s"] == 4.0
    assert f["filtered_share"] == 0.75 and f["success_rate"] == 0.5
    assert f["commanded_power_w"] == pytest.approx(1.0)
    assert f["drain_rate"] == pytest.approx(3.0 / 6.0)
    none = run_figures([_rec(False, 1.0, 0.0, 2.0, 0.0)])
    assert math.isnan(none["energy_per_m"]) and math.isnan(none["time_to_exit_s"])


def test_less_energy_than_the_baseline_holds_only_when_every_pair_says_so() -> None:
    s = Setting(6, -0.5)

    def rows(config: str, values: list[float]) -> list[dict]:
        return [{"config": config, "budget": 6.0, "flow": "-0.5", "energy_per_m": v,
                 "commanded_power_w": v} for v in values]  # fmt: skip

    clear = compare_to_baseline(rows("agnostic", [5, 6, 7]) + rows("eb8", [2, 3, 4]),
                                ["agnostic", "eb8"], [s])  # fmt: skip
    assert [c["metric"] for c in clear] == ["energy_per_m", "commanded_power_w"]
    assert clear[0]["p_lower"] == 1.0 and clear[0]["verdict"] == "holds"
    mixed = compare_to_baseline(rows("agnostic", [3, 5, 7]) + rows("eb8", [2, 4, 6, 8]),
                                ["agnostic", "eb8"], [s])  # fmt: skip
    assert mixed[0]["verdict"] == "inconclusive"


def _write_runs(root) -> None:
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    for config, seed in (("agnostic", 0), ("agnostic", 1), ("eb8", 0), ("eb8", 1)):
        agent = Agent(maze_agent_config(seed=seed))
        extra = {"env": env_spaces_meta(), "run": {"env_config": config, "seed": seed}}
        save_checkpoint(root / config / f"seed{seed}" / "checkpoint", agent, extra_meta=extra)


def test_efficiency_command_behind_the_layer(tmp_path) -> None:
    runs = tmp_path / "runs"
    _write_runs(runs)
    out = tmp_path / "eff"
    code = cli.main(["evaluate", "efficiency", "--runs", str(runs), "--episodes", "2",
                     "--budgets", "6", "--flows=-0.5,none", "--max-steps", "10", "--local",
                     "--out", str(out)])  # fmt: skip
    assert code == 0
    with open(out / "efficiency_runs.csv", newline="", encoding="utf-8") as f:
        per_seed = list(csv.DictReader(f))
    assert len(per_seed) == 4 * 2  # runs x settings
    assert {r["flow"] for r in per_seed} == {"-0.5", "none"}
    with open(out / "efficiency_episodes.csv", newline="", encoding="utf-8") as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == 4 * 2 * 2
    for e in episodes:
        assert 0.0 <= float(e["filtered_share"]) <= 1.0
        assert float(e["energy_used"]) >= 0.0
    # Paired: every model and setting ran the same episode seeds.
    assert len({(e["episode"], e["episode_seed"]) for e in episodes}) == 2
    # The layer holds a -0.5 W limit: no episode drains faster than the limit allows, and
    # what the commands asked for is at least what was let through.
    for e in episodes:
        drained = float(e["energy_used"]) / float(e["duration_s"])
        assert float(e["commanded_power_w"]) >= drained - 1e-6
        if e["flow"] == "-0.5":
            assert drained <= 0.5 + 1e-6
    claims = (out / "efficiency_claims.csv").read_text(encoding="utf-8").splitlines()
    assert len(claims) == 1 + 2 * 2  # eb8 against agnostic, two figures, two settings
    assert (out / "efficiency.png").stat().st_size > 0
    assert "energy per metre" in (out / "efficiency.md").read_text(encoding="utf-8")


def test_efficiency_command_refuses_a_missing_directory(tmp_path, capsys) -> None:
    code = cli.main(["evaluate", "efficiency", "--runs", str(tmp_path / "nope"),
                     "--out", str(tmp_path / "o")])  # fmt: skip
    assert code == 2
    assert "is not a directory" in capsys.readouterr().err


def test_traces_command_writes_one_episode_per_config(tmp_path) -> None:
    runs = tmp_path / "runs"
    _write_runs(runs)
    out = tmp_path / "traces"
    code = cli.main(["evaluate", "traces", "--runs", str(runs), "--max-steps", "5",
                     "--out", str(out)])  # fmt: skip
    assert code == 0
    with open(out / "traces.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    # The lowest seed of each config; 100 ticks per env step, at most 5 steps.
    assert {(r["config"], r["seed"]) for r in rows} == {("agnostic", "0"), ("eb8", "0")}
    for config in ("agnostic", "eb8"):
        mine = [r for r in rows if r["config"] == config]
        assert 0 < len(mine) <= 500
        for r in mine:
            alpha, flow = float(r["alpha"]), float(r["tank_flow"])
            assert 0.0 <= alpha <= 1.0
            assert flow >= float(r["flow_limit"]) - 1e-6  # the layer holds the limit
            if alpha > 0 and flow < 0:
                assert float(r["commanded_flow"]) <= flow + 1e-9  # it asked for at least that
    assert (out / "traces.png").stat().st_size > 0


def test_training_energy_figure_from_a_real_recording(tmp_path, capsys) -> None:
    """A short run in process, every episode traced into its recording; the figure of its
    first and last traced episode, and a clear refusal where there is no recording."""
    from training import TrainConfig, train

    run = tmp_path / "run"
    train(TrainConfig(config="eb8", env_steps=120, max_steps=20, warmup=60, random_warmup=60,
                      fragment=20, trace_every=1, ray=False, progress=False,
                      pretrain_data="none", tensorboard=False, out=str(run),
                      precision="auto"))  # fmt: skip
    # The checkpoint records what --precision auto resolved to, in its config and run metadata.
    import json

    meta = json.loads((run / "checkpoint" / "meta.json").read_text(encoding="utf-8"))
    choice = meta["extra"]["run"]["learner_precision"]
    assert choice["requested"] == "auto" and choice["precision"] in ("fp32", "bf16")
    assert meta["config"]["precision"] == choice["precision"]
    png = tmp_path / "energy.png"
    assert cli.main(["evaluate", "training-energy", "--run", str(run), "--out", str(png)]) == 0
    assert png.stat().st_size > 0
    assert cli.main(["evaluate", "training-energy", "--run", str(tmp_path), "--out",
                     str(png)]) == 2  # fmt: skip
    assert "no training.rrd" in capsys.readouterr().err


def test_claim_3_reads_the_efficiency_experiment() -> None:
    from training import report_claims as rc

    def row(metric: str, flow: str, verdict: str, low: float = 0.8) -> dict:
        return {"metric": metric, "config": "eb8", "budget": "6", "flow": flow,
                "verdict": verdict, "p_ci_low": str(low)}  # fmt: skip

    rows = [row("commanded_power_w", f, "holds") for f in ("-0.5", "none")]
    rows += [
        row("energy_per_m", "-0.5", "does not hold", 0.0),
        row("energy_per_m", "none", "holds"),
    ]
    v, text = rc.claim_aware_drain({"efficiency_claims": rows})
    assert v == rc.HOLDS and "2 of 2 settings" in text and "-0.5 W at 6 J: does not hold" in text
    rows[0] = row("commanded_power_w", "-0.5", "inconclusive", 0.3)
    assert rc.claim_aware_drain({"efficiency_claims": rows})[0] == rc.INCONCLUSIVE
    # Without the experiment, the drain rates of the deployment decide as before.
    assert rc.claim_aware_drain({})[0] == rc.UNTESTED
