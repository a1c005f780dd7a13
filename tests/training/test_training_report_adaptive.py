"""The results report with self-adaptive configs (``ad<B>``, ``ad<B>-ef<F>``): their place in
the tightness order, the sweep table's order, the claims and the deployment figures."""

import csv

import pytest

from training import report, training_claims
from training.evaluation import DEPLOY_COLUMNS, plot_deploy


def _write(path, columns, rows):
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerows(rows)


def test_adaptive_is_never_looser_than_its_fixed_twin():
    assert report.tighter("ad8", "eb8") and not report.tighter("eb8", "ad8")
    assert report.tighter("ad8-ef7", "eb8-ef7") and not report.tighter("eb8-ef7", "ad8-ef7")
    # Through the twin: ad8-ef7 <= eb8-ef7 <= eb8 <= agnostic.
    assert report.tighter("ad8-ef7", "eb8") and report.tighter("ad8", "agnostic")
    assert report.tighter("ad8", "eb10") and report.tighter("ad8", "ad10")
    assert report.tighter("ad8-ef3", "ad8-ef7") and report.tighter("ad8-ef7", "ad8")
    # A fixed tank is looser in free space than any adaptive one: never tighter.
    assert not report.tighter("eb4", "ad8") and not report.tighter("eb8", "ad10")
    assert not report.tighter("ad10", "eb8")  # looser outer budget: not comparable
    assert not report.tighter("ad8", "ad8") and not report.tighter("ad8", "eb8-ef7")
    # The fixed order is unchanged.
    assert report.tighter("eb4", "eb8") and not report.tighter("eb8", "eb8")


def test_training_claim_compares_adaptive_configs_with_their_twins():
    means = {"agnostic": 9, "eb8": 6, "ad8": 7, "eb8-ef7": 3, "ad8-ef7": 2}

    def tables() -> dict:
        rows = [{"config": c, "successes_mean": str(m)} for c, m in means.items()]
        # Two seeds per config, 0.2 either side of the mean: the configs never overlap.
        trials = [{"config": c, "successes": str(m + d)} for c, m in means.items()
                  for d in (-0.2, 0.2)]  # fmt: skip
        return {"sweep": rows, "trials": trials}

    verdict, text = report.claim_training_cost(tables())
    assert verdict == report.FAILS
    assert "ad8 7.0 vs eb8 6.0" in text
    # Listed in config_order: each adaptive config right after its fixed twin.
    assert "agnostic 9.0, eb8 6.0, ad8 7.0, eb8-ef7 3.0, ad8-ef7 2.0" in text
    means["ad8"] = 5
    assert report.claim_training_cost(tables())[0] == report.HOLDS


def test_report_tables_and_figures_take_adaptive_names(tmp_path):
    sweep, mt, dp = tmp_path / "sweep", tmp_path / "mt", tmp_path / "dp"
    for d in (sweep, mt, dp):
        d.mkdir()
    configs = ["ad8-ef7", "eb8", "agnostic", "ad8", "eb8-ef7"]  # not in config_order
    _write(
        sweep / "summary.csv",
        ["config", "seeds", "successes_mean", "successes_sd"],
        [
            {"config": c, "seeds": 2, "successes_mean": 5 - i, "successes_sd": 1}
            for i, c in enumerate(configs)
        ],
    )
    mt_cols = ["config", "seeds", "episodes_per_seed", "successes_mean", "successes_sd"]
    mt_cols += [f"{k}_violations" for k in ("force", "tank", "flow")]
    _write(
        mt / "model_test.csv",
        mt_cols,
        [{**dict.fromkeys(mt_cols, 0), "config": c, "episodes_per_seed": 3} for c in configs],
    )
    deploy_rows = [
        {**dict.fromkeys(DEPLOY_COLUMNS, 1), "config": c, "mode": m, "success_rate": 0.5}
        for c in ("agnostic", "eb8", "ad8")
        for m in ("no-layer", "layer")
    ]
    _write(dp / "deploy_summary.csv", DEPLOY_COLUMNS, deploy_rows)
    _write(
        dp / "energy_progress.csv",
        ["config", "mode", "step", "time_s", "episodes", "energy_mean", "energy_sd"],
        [
            {
                "config": r["config"],
                "mode": r["mode"],
                "step": s,
                "time_s": s * 0.1,
                "episodes": 1,
                "energy_mean": 8 - s,
                "energy_sd": 0,
            }
            for r in deploy_rows
            for s in range(3)
        ],
    )
    _write(
        dp / "durations.csv",
        ["config", "mode", "bin_lo", "bin_hi", "count"],
        [
            {"config": r["config"], "mode": r["mode"], "bin_lo": 0, "bin_hi": 1, "count": 1}
            for r in deploy_rows
        ],
    )
    plot_deploy(dp)
    for name in ("deploy_outcomes", "energy_progress", "durations"):
        assert (dp / f"{name}.png").is_file()
    text = report.build_report(
        tmp_path / "docs" / "README.md", sweep_dir=sweep, model_test_dir=mt, deploy_dir=dp
    ).read_text()
    table = text[text.index("## Training sweep") : text.index("## Model test")]
    rows = [ln.split("|")[1].strip() for ln in table.splitlines() if ln.startswith("| ")]
    assert rows[0] == "config"  # the header
    order = [r for r in rows[1:] if not set(r) <= set("-: ")]
    assert order == ["agnostic", "eb8", "ad8", "eb8-ef7", "ad8-ef7"]
    model_test = text[text.index("## Model test") : text.index("## Deployment")]
    assert "| ad8-ef7 |" in model_test and "| ad8 |" in model_test
    deploy = text[text.index("## Deployment") : text.index("claims next to ours")]
    assert "| ad8 | layer |" in deploy and "](../dp/energy_progress.png)" in deploy


@pytest.mark.parametrize("name", ["ad8", "ad8-ef7"])
def test_tightness_of_adaptive_names_uses_the_outer_tank(name):
    enforce, budget, flow, adaptive = training_claims._tightness(name)
    twin = training_claims._tightness("eb" + name[2:])
    assert (enforce, budget, flow) == twin[:3] and adaptive and not twin[3]
