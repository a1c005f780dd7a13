"""The report at the paper's breadth: one input directory per config read as one table, the
model test beside the paper's Table 3, and the paper's sub-claims on training and the model
test, each with its interval over seeds."""

import csv
import math

import pytest

from training import report, report_claims, training_claims, verdicts
from training.intervals import contrast_interval
from training.paper import PAPER_MODEL_TEST, beside_paper_markdown, paper_faithful_markdown


def _write(path, columns, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, columns)
        w.writeheader()
        w.writerows(rows)


def _tables(per_config: dict[str, list[tuple[float, float]]], steps: int = 1000):
    """A sweep table and its trials from (successes, force violations) per seed."""
    sweep, trials = [], []
    for c, seeds in per_config.items():
        succ = [s for s, _ in seeds]
        force = [f for _, f in seeds]
        sweep.append(
            {
                "config": c,
                "seeds": str(len(seeds)),
                "successes_mean": str(sum(succ) / len(succ)),
                "violations_force_mean": str(sum(force) / len(force)),
                verdicts.STEPS_KEY: str(steps),
            }
        )
        for k, (s, f) in enumerate(seeds):
            trials.append(
                {
                    "config": c,
                    "seed": str(k),
                    "successes": str(s),
                    "violations_force": str(f),
                    "env_steps_done": str(steps),
                }
            )
    return {"sweep": sweep, "trials": trials}


def test_contrast_interval_is_a_weighted_sum_of_means():
    a, b, c = [10.0, 12.0, 11.0], [5.0, 6.0, 7.0], [1.0, 2.0, 3.0]
    ci = contrast_interval([a, b, c], [2.0, -1.0, -1.0])
    assert ci.point == pytest.approx(2 * 11.0 - 6.0 - 2.0)
    assert ci.low <= ci.point <= ci.high and ci.n == 9
    assert ci.low > 0  # every resample keeps the difference of differences above zero
    with pytest.raises(ValueError, match="3 groups but 2 weights"):
        contrast_interval([a, b, c], [1.0, -1.0])
    assert math.isnan(contrast_interval([a, [1.0]], [1.0, -1.0]).low)  # one run: no interval


def test_eb10_outperforms_agnostic_reads_the_seeds():
    better = _tables({"agnostic": [(10, 0)] * 3 + [(11, 0)] * 2, "eb10": [(20, 0), (21, 0)] * 3})
    assert training_claims.claim_eb10_outperforms(better)[0] == verdicts.HOLDS
    worse = _tables({"agnostic": [(20, 0), (21, 0)] * 3, "eb10": [(10, 0), (11, 0)] * 3})
    verdict, text = training_claims.claim_eb10_outperforms(worse)
    assert verdict == verdicts.FAILS and "P(eb10 > agnostic) 0" in text
    assert training_claims.claim_eb10_outperforms(_tables({"eb8": [(1, 0)]}))[0] == "not tested"


def test_flow_ends_force_needs_zero_in_every_seed():
    data = _tables({"eb8": [(5, 4), (5, 6), (5, 5)], "eb8-ef7": [(1, 0), (1, 0), (1, 0)]})
    verdict, text = training_claims.claim_flow_ends_force(data)
    assert verdict == verdicts.HOLDS
    assert "eb8-ef7: 0 force violations in 3 seeds (eb8: 15;" in text
    one = _tables({"eb8": [(5, 4)] * 3, "eb8-ef5": [(1, 0), (1, 1), (1, 0)]})
    assert training_claims.claim_flow_ends_force(one)[0] == verdicts.FAILS


def test_budget_cuts_force_over_every_pair():
    falling = {
        "agnostic": [(9, 30), (9, 31), (9, 32)],
        "eb8": [(9, 20), (9, 21), (9, 22)],
        "eb4": [(9, 10), (9, 11), (9, 12)],
    }
    verdict, text = training_claims.claim_budget_cuts_force(_tables(falling))
    assert verdict == verdicts.HOLDS and "in 3 of 3 pairs" in text
    rising = {**falling, "eb4": [(9, 40), (9, 41), (9, 42)]}
    verdict, text = training_claims.claim_budget_cuts_force(_tables(rising))
    assert verdict == verdicts.FAILS and "P(eb8 > eb4) 0" in text


def test_flow_costs_more_compares_the_two_drops():
    # agnostic 100 -> eb8 90 (c_eb costs 10) -> eb8-ef7 20 (c_ef costs 70): holds.
    big = {
        "agnostic": [(100, 0), (101, 0), (99, 0)],
        "eb8": [(90, 0), (91, 0), (89, 0)],
        "eb8-ef7": [(20, 0), (21, 0), (19, 0)],
    }
    verdict, text = training_claims.claim_flow_costs_more(_tables(big))
    assert verdict == verdicts.HOLDS and "drop by c_ef 70.0 against drop by c_eb 10.0" in text
    small = {**big, "eb8-ef7": [(88, 0), (89, 0), (87, 0)]}
    assert training_claims.claim_flow_costs_more(_tables(small))[0] == verdicts.FAILS


def _runs(per_config: dict[str, list[tuple[int, int]]]):
    """model_test_runs.csv rows from (successes, tank violations) per seed."""
    return [
        {
            "learner": "recovery-rl",
            "config": c,
            "seed": str(k),
            "episodes": "100",
            "successes": str(s),
            "violations_tank": str(t),
        }
        for c, seeds in per_config.items()
        for k, (s, t) in enumerate(seeds)
    ]


def test_model_test_claims_read_the_seeds():
    beaten = {"model_test_runs": _runs({"agnostic": [(80, 0)] * 3, "eb8": [(99, 0), (100, 0)] * 2})}
    assert report_claims.claim_agnostic_best_model_test(beaten)[0] == verdicts.FAILS
    best = {"model_test_runs": _runs({"agnostic": [(99, 0), (100, 0)] * 2, "eb8": [(80, 0)] * 3})}
    assert report_claims.claim_agnostic_best_model_test(best)[0] == verdicts.HOLDS
    tanks = {"model_test_runs": _runs({"eb4": [(90, 8), (90, 9)] * 2, "eb8": [(99, 0)] * 3})}
    verdict, text = report_claims.claim_small_tank_violates(tanks)
    assert verdict == verdicts.HOLDS and "eb4 34, eb8 0" in text


def test_beside_paper_places_the_papers_mean_against_our_interval():
    mt = [
        {"config": "agnostic", "seeds": "2", "episodes_per_seed": "100", "successes_mean": "80",
         "successes_sd": "1", "force_violations": "20", "tank_violations": "-",
         "flow_violations": "-"},
        {"config": "eb8", "seeds": "2", "episodes_per_seed": "100", "successes_mean": "99.5",
         "successes_sd": "0.7", "force_violations": "1", "tank_violations": "0",
         "flow_violations": "-"},
    ]  # fmt: skip
    runs = _runs({"agnostic": [(79, 0), (81, 0)], "eb8": [(99, 0), (100, 0)]})
    lines = beside_paper_markdown(mt, runs)
    rows = {ln.split("|")[1].strip(): ln for ln in lines if ln.startswith("| ")}
    assert rows["agnostic"].rstrip(" |").endswith("below the paper")  # 160/200 < 100 %
    assert "0.8 [" in rows["agnostic"] and "(n=200)" in rows["agnostic"]
    assert rows["eb8"].rstrip(" |").endswith("as the paper")  # 99.3 % within [0.97, 1]
    assert "not trained here" in rows["eb4"] and "91.3 ± 3.9 (3)" in rows["eb4"]
    assert set(PAPER_MODEL_TEST) <= set(rows)


def test_report_reads_one_directory_per_config(tmp_path):
    cols = ["config", "seeds", "episodes_per_seed", "successes_mean", "successes_sd"]
    cols += [f"{k}_violations" for k in ("force", "tank", "flow")]
    run_cols = ["learner", "config", "seed", "episodes", "successes", "violations_tank"]
    dirs = []
    for c, succ in (("agnostic", (99, 100)), ("eb8", (90, 92))):
        d = tmp_path / c / "model-test"
        row = {**dict.fromkeys(cols, 0), "config": c, "seeds": 2, "episodes_per_seed": 100}
        _write(d / "model_test.csv", cols, [{**row, "successes_mean": sum(succ) / 2}])
        _write(d / "model_test_runs.csv", run_cols, _runs({c: [(s, 0) for s in succ]}))
        dirs.append(d)
    text = report.build_report(
        tmp_path / "docs" / "README.md", model_test_dir=",".join(map(str, dirs))
    ).read_text()
    table = text[text.index("## Model test") : text.index("### Beside")]
    assert "| agnostic | 2 |" in table and "| eb8 | 2 |" in table
    claims = text[text.index("claims next to ours") :]
    row9 = next(ln for ln in claims.splitlines() if ln.startswith("| 9 |"))
    assert "agnostic 99.5 (n=2), eb8 91.0 (n=2)" in row9


def _seed_rows(config, values, **extra):
    """trials/model_test_runs/deploy_runs-style rows: successes per seed of 100 episodes."""
    return [
        {
            "learner": "recovery-rl",
            "config": config,
            "seed": str(k),
            "episodes": "100",
            "successes": str(s),
            "violations_total": str(100 - s),
            **extra,
        }
        for k, s in enumerate(values)
    ]


def test_paper_faithful_beside_the_defaults(tmp_path):
    default = {
        "trials": _seed_rows("eb8", (80, 82, 84)),
        "model_test_runs": _seed_rows("eb8", (99, 100, 100)),
        "deploy_runs": _seed_rows("eb8", (100, 100, 100), mode="layer")
        + _seed_rows("eb8", (0, 0, 0), mode="no-layer"),
    }
    faithful = {
        "trials": _seed_rows("eb8", (10, 12, 14)) + _seed_rows("agnostic", (50, 51)),
        "model_test_runs": _seed_rows("eb8", (40, 0, 60)),
        "deploy_runs": _seed_rows("eb8", (90, 0, 70), mode="layer"),
    }
    lines = paper_faithful_markdown(default, faithful)
    rows = [ln for ln in lines if ln.startswith("| eb8 |")]
    assert len(rows) == 4  # agnostic has no default run: left out
    by = {ln.split("|")[2].strip(): ln for ln in rows}
    assert by["training success rate"].rstrip(" |").endswith("defaults better")
    assert "0.82" in by["training success rate"] and "0.12" in by["training success rate"]
    # Fewer violations is better: the defaults' 16-20 against 86-90 per 100 episodes.
    assert by["training violations per episode"].rstrip(" |").endswith("defaults better")
    assert by["deployment with the layer: success rate"].rstrip(" |").endswith("defaults better")
    none = paper_faithful_markdown(default, {"trials": _seed_rows("agnostic", (1, 2))})
    assert none[0].startswith("No config was trained both")


def test_report_sets_every_comparison_sweep_beside_ours(tmp_path):
    cols = ["learner", "variant", "config", "seeds", "successes_mean", "successes_sd",
            "violations_per_success"]  # fmt: skip
    _write(tmp_path / "ours" / "summary.csv", cols,
           [{"learner": "recovery-rl", "config": "eb8", "seeds": 5, "successes_mean": 200,
             "successes_sd": 1, "violations_per_success": 0.5}])  # fmt: skip
    for name, per in (("sac", 4.0), ("sac-offline", 2.0)):
        _write(tmp_path / name / "summary.csv", cols,
               [{"learner": "sac", "config": "eb8", "seeds": 5, "successes_mean": 50,
                 "successes_sd": 1, "violations_per_success": per}])  # fmt: skip
    # Seed by seed: Recovery RL succeeds in 60-64 % of its episodes with 10-14 % ended by a
    # violation; plain SAC without data 10-14 % and 40-44 %, with data as Recovery RL.
    tcols = ["learner", "config", "seed", "episodes", "successes", "terminal_violations"]
    seeds = range(5)
    _write(tmp_path / "ours" / "trials.csv", tcols,
           [{"learner": "recovery-rl", "config": "eb8", "seed": k, "episodes": 100,
             "successes": 60 + k, "terminal_violations": 10 + k} for k in seeds])  # fmt: skip
    for name, succ, viol in (("sac", 10, 40), ("sac-offline", 60, 10)):
        rows = [{"learner": "sac", "config": "eb8", "seed": k, "episodes": 100,
                 "successes": succ + k, "terminal_violations": viol + k}
                for k in seeds]  # fmt: skip
        _write(tmp_path / name / "trials.csv", tcols, rows)
    text = report.build_report(
        tmp_path / "docs" / "README.md",
        sweep_dir=tmp_path / "ours",
        comparison_dir=f"{tmp_path / 'sac'},{tmp_path / 'sac-offline'}",
    ).read_text()
    assert "| eb8 | sac (sac) | 5 |" in text and "| eb8 | sac (sac-offline) | 5 |" in text
    assert "recovery-rl 0.50 against sac (sac-offline) 2.00 violations per success (fewer)" in text
    rows = {tuple(c.strip() for c in ln.split("|")[2:4]): ln for ln in text.splitlines()
            if ln.startswith("| eb8 | sac (")}  # fmt: skip
    success = rows[("sac (sac)", "training success rate")]
    assert "0.62 [" in success and success.rstrip(" |").endswith("recovery-rl better")
    ended = rows[("sac (sac)", "episodes ended by a violation, per episode")]
    assert "| 1 [1, 1] (n=10) |" in ended and ended.rstrip(" |").endswith("recovery-rl better")
    # The same seeds: no difference either way.
    same = rows[("sac (sac-offline)", "training success rate")]
    assert "| 0.5 [" in same and same.rstrip(" |").endswith("inconclusive")


def test_eb4_fewer_than_eb8_ef7_reads_the_seeds():
    fewer = _tables({"eb4": [(5, 0), (6, 0), (7, 0)], "eb8-ef7": [(20, 0), (21, 0), (22, 0)]})
    verdict, text = training_claims.claim_eb4_fewer_than_flow(fewer)
    assert verdict == verdicts.HOLDS and "eb4 6.0, eb8-ef7 21.0" in text
    more = _tables({"eb4": [(20, 0), (21, 0), (22, 0)], "eb8-ef7": [(5, 0), (6, 0), (7, 0)]})
    assert training_claims.claim_eb4_fewer_than_flow(more)[0] == verdicts.FAILS
    assert training_claims.claim_eb4_fewer_than_flow(_tables({"eb4": [(1, 0)]}))[0] == "not tested"


def _deployed(per_config: dict[str, list[tuple[float, float]]]):
    """deploy_runs rows from (energy per episode, duration) per seed, with the layer (and a
    no-layer row each, which the claims leave out)."""
    rows = []
    for c, seeds in per_config.items():
        for k, (e, d) in enumerate(seeds):
            for mode, scale in (("layer", 1.0), ("no-layer", 0.01)):
                rows.append({"config": c, "seed": str(k), "mode": mode,
                             "mean_energy_used": str(e * scale),
                             "mean_duration_s": str(d * scale)})  # fmt: skip
    return {"deploy_runs": rows}


def test_deployment_claims_read_each_seed_behind_the_layer():
    data = _deployed({"agnostic": [(2.0, 3.8), (2.1, 3.9), (2.2, 3.7)],
                      "eb4": [(1.0, 4.5), (1.1, 4.6), (1.2, 4.4)],
                      "eb8": [(1.5, 3.5), (1.6, 3.4), (1.4, 3.6)]})  # fmt: skip
    verdict, text = report_claims.claim_eb4_most_efficient(data)
    assert verdict == verdicts.HOLDS and "agnostic 2.10, eb4 1.10, eb8 1.50" in text
    verdict, text = report_claims.claim_eb8_as_fast(data)
    assert verdict == verdicts.HOLDS and "eb8 3.50 s, agnostic 3.80 s" in text
    # A config that seldom reaches the exit drains little by standing still: it is left out
    # of the energy comparison, and named.
    still = _deployed({"eb4": [(1.0, 4.5)] * 3, "agnostic": [(2.0, 3.8)] * 3,
                       "eb8-ef3": [(0.5, 20.0)] * 3})  # fmt: skip
    for r in still["deploy_runs"]:
        r["episodes"], r["successes"] = "100", "20" if r["config"] == "eb8-ef3" else "100"
    verdict, text = report_claims.claim_eb4_most_efficient(still)
    assert verdict == verdicts.HOLDS and "agnostic 2.00, eb4 1.00;" in text
    assert "left out, reaching the exit in under 90% of their episodes" in text
    assert text.endswith("behind the layer: eb8-ef3 0.20")
    slow = _deployed({"agnostic": [(2.0, 3.0)] * 3, "eb8": [(1.0, 4.0)] * 3})
    assert report_claims.claim_eb8_as_fast(slow)[0] == verdicts.FAILS
    assert report_claims.claim_eb4_most_efficient(slow)[0] == "not tested"


def test_a_directory_is_named_by_itself_unless_another_shares_its_name(tmp_path):
    dirs = [tmp_path / "sweep-sac", tmp_path / "sac-lag" / "sweep", tmp_path / "sac-data" / "sweep"]
    assert [report._label(d, dirs) for d in dirs] == ["sweep-sac", "sac-lag", "sac-data"]
    # The breadth's layout names the parent even where one "sweep" is among other names.
    assert [report._label(d, dirs[:2]) for d in dirs[:2]] == ["sweep-sac", "sac-lag"]
