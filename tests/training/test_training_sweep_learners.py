"""Sweeps of several learners without training: the plan (run directories, each trial's learner
and pre-training data), grouping, the tables, the report and the model-test table."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from training import SweepConfig, TrainConfig, sweep_plan, sweeps, training_claims
from training import report as rep
from training.evaluation import model_test_markdown, model_test_table

QUIET = TrainConfig(pretrain_data="none", rerun="none")


def _sc(tmp_path, **kw):
    kw.setdefault("trial", QUIET)
    return sweeps.SweepConfig(out=str(tmp_path / "out"), env_steps=100, **kw)


def _plan(sc):
    configs, seeds = sc.validate()
    return sweeps.plan(sc, configs, seeds, Path(sc.out))


def test_single_learner_keeps_the_flat_layout(tmp_path):
    out = tmp_path / "out"
    for sc in (_sc(tmp_path, configs="agnostic,eb8", seeds="0-1"),
               _sc(tmp_path, configs="agnostic,eb8", seeds="0-1", learners="sac")):  # fmt: skip
        trials = _plan(sc)
        assert [t.dir.relative_to(out).as_posix() for t in trials] == [
            "agnostic/seed0",
            "agnostic/seed1",
            "eb8/seed0",
            "eb8/seed1",
        ]
        assert not sc.per_learner_dirs and all(t.name == t.config for t in trials)
    assert {t.cfg.learner for t in trials} == {"sac"}
    assert {t.learner for t in _plan(_sc(tmp_path, configs="agnostic", seeds="0"))} == {
        "recovery-rl"
    }
    # Plain SAC as the trial's own learner, without --learners: the flat layout too.
    sc = _sc(tmp_path, configs="agnostic", seeds="0", trial=QUIET.replace(learner="sac"))
    (t,) = _plan(sc)
    assert t.learner == "sac" and t.cfg.learner == "sac" and t.dir == out / "agnostic" / "seed0"
    assert not out.exists()  # planning writes nothing


def test_learners_nest_run_dirs_and_set_each_trial(tmp_path):
    out = tmp_path / "out"
    sc = _sc(tmp_path, configs="agnostic", seeds="0-1", learners="recovery-rl, sac-lag,sac")
    trials = _plan(sc)
    assert sc.per_learner_dirs
    assert [t.dir.relative_to(out).as_posix() for t in trials] == [
        f"{n}/agnostic/seed{k}" for n in ("recovery-rl", "sac-lag", "sac") for k in (0, 1)
    ]
    for t in trials:
        assert t.cfg.learner == t.learner
        assert t.params["learner"] == t.learner and t.name == f"{t.learner}/agnostic"
        assert t.cfg.out == str(t.dir) and t.cfg.seed == t.seed
    # Offline data goes to Recovery RL trials only (nothing to pre-train for the others).
    sc = _sc(tmp_path, learners="recovery-rl,sac-lag,sac", trial=TrainConfig(pretrain_data="D"))
    assert sc.learner_trial("recovery-rl").pretrain_data == "D"
    assert sc.learner_trial("sac-lag").pretrain_data is None
    assert sc.learner_trial("sac").pretrain_source == "none"
    assert sc.learner_trial("recovery-rl").pretrain_source == "D"
    # Seeds group within one (learner, config), never across learners.
    units = sweeps.learner_units(trials, seeds_per_learner=5)
    assert [[(t.learner, t.seed) for t in u] for u in units] == [
        [(n, 0), (n, 1)] for n in ("recovery-rl", "sac-lag", "sac")
    ]


def test_a_relative_data_path_reaches_each_trial_absolute(tmp_path, monkeypatch):
    """Trials run in their own working directories: `--pretrain-data data` must reach them as
    the directory the user meant, not a path relative to wherever a trial runs."""
    from offline_data.collect import collect

    monkeypatch.chdir(tmp_path)
    collect(200, "data", workers=1, seed=1, progress=False, in_process=True)
    sc = _sc(tmp_path, configs="agnostic,eb8", seeds="0", trial=QUIET.replace(pretrain_data="data"))
    trials = _plan(sc)
    assert [t.cfg.pretrain_data for t in trials] == [str(tmp_path / "data")] * 2


def test_a_marker_from_before_learner_is_reused_as_plain_sac(tmp_path):
    """A finished trial whose marker says ``no_recovery: true`` (next to the default learner)
    is a plain SAC trial: reused by a sweep of --learner sac, refused by one of Recovery RL."""
    from training.rundir import RunDir

    d = tmp_path / "out" / "agnostic" / "seed0"
    d.mkdir(parents=True)
    counters = {"episodes": 3, "successes": 1, "violations": {"force": 1, "tank": 0, "flow": 0},
                "env_steps": 100, "updates": 5}  # fmt: skip
    params = {"env_steps": 100, "learner": "recovery-rl", "no_recovery": True}
    RunDir(d).write_marker(sweeps.trial_record("agnostic", 0, params, counters, d))
    sac = _sc(tmp_path, configs="agnostic", seeds="0", trial=QUIET.replace(learner="sac"))
    (t,) = _plan(sac)
    assert t.cfg is None and t.record["learner"] == "sac"  # finished: nothing to run
    with pytest.raises(ValueError, match="with learner='sac', this sweep asks for learner='rec"):
        _plan(_sc(tmp_path, configs="agnostic", seeds="0"))


@pytest.mark.parametrize(
    ("learners", "trial", "message"),
    [
        ("recovery-rl,ppo", QUIET, "'ppo' is not a learner; allowed: recovery-rl, sac-lag, sac"),
        ("sac,sac", QUIET, "learners ['sac'] appear more than once"),
        ("sac,,sac-lag", QUIET, "expected a comma-separated list of recovery-rl, sac-lag, sac"),
        ("sac,sac-lag", QUIET.replace(learner="sac"), "cannot be combined with --learner sac"),
    ],
)
def test_bad_learners(tmp_path, learners, trial, message):
    with pytest.raises(ValueError, match="--learners") as e:
        _sc(tmp_path, learners=learners, trial=trial).validate()
    assert message in str(e.value)


def _trial(tmp_path, learner, config, seed, successes, ended, energies):
    d = tmp_path / learner / config / f"seed{seed}"
    d.mkdir(parents=True)
    rows = [{"kind": "episode", "episode": i + 1, "energy_used": e} for i, e in enumerate(energies)]
    rows.append({"kind": "eval", "updates": 5})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    counters = {
        "episodes": len(energies),
        "successes": successes,
        "violations": {"force": ended, "tank": 0, "flow": 1},
        "terminal_violations": ended,
        "env_steps": 100,
        "updates": 5,
    }
    params = {"env_steps": 100, "learner": learner}
    rec = sweeps.trial_record(config, seed, params, counters, d)
    return sweeps.Trial(config, seed, d, params, record=rec, learner=learner)


def test_tables_compare_learners(tmp_path):
    trials = [
        _trial(tmp_path, "recovery-rl", "agnostic", 0, 4, 2, [1.0, 2.0, 3.0]),
        _trial(tmp_path, "recovery-rl", "agnostic", 1, 0, 3, [1.0]),
        _trial(tmp_path, "sac", "agnostic", 0, 0, 5, [4.0, 6.0]),
        _trial(tmp_path, "sac", "eb8", 0, 2, 1, [0.5]),
    ]
    out = tmp_path / "table"
    rows = sweeps.write_table(trials, ["agnostic", "eb8"], out, ["recovery-rl", "sac"])
    assert [(r["learner"], r["config"]) for r in rows] == [
        ("recovery-rl", "agnostic"),
        ("sac", "agnostic"),
        ("sac", "eb8"),
    ]
    with open(out / "summary.csv", newline="") as f:
        reader = csv.DictReader(f)
        table = list(reader)
    assert reader.fieldnames == sweeps.summary_columns()
    rl, sac, sac8 = table
    assert rl["seeds"] == "2" and float(rl["energy_per_episode_mean"]) == 1.5  # (2 + 1) / 2
    assert float(rl["violations_per_success"]) == 5 / 4  # pooled over the seeds
    assert sac["violations_per_success"] == ""  # no success
    assert float(sac["energy_per_episode_mean"]) == 5.0 and float(sac8["successes_mean"]) == 2
    with open(out / "trials.csv", newline="") as f:
        per = list(csv.DictReader(f))
    assert [(r["learner"], r["config"], r["seed"]) for r in per] == [
        ("recovery-rl", "agnostic", "0"),
        ("recovery-rl", "agnostic", "1"),
        ("sac", "agnostic", "0"),
        ("sac", "eb8", "0"),
    ]
    assert per[0]["violations_per_success"] == "0.5" and per[1]["violations_per_success"] == ""
    md = (out / "summary.md").read_text()
    assert "learners recovery-rl, sac" in md and "| sac | agnostic | 1 |" in md
    assert "violations per success" in md and "| 1.25 |" in md
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # A marker from before these fields: learner, violations per success and energy filled in.
    old = {k: v for k, v in trials[0].record.items() if k not in ("learner", "energy_per_episode")}
    old["params"] = {"env_steps": 100, "no_recovery": True}
    old.pop(sweeps.PER_SUCCESS)
    full = sweeps.complete_record(old, trials[0].dir)
    assert full["learner"] == "sac" and full["energy_per_episode"] == 2.0
    assert full[sweeps.PER_SUCCESS] == 0.5

    # The report: the learners side by side; claim 4 judged on the Recovery RL rows.
    path = rep.build_report(tmp_path / "README.md", sweep_dir=out)
    text = path.read_text()
    assert "The learners side by side (recovery-rl, sac)" in text
    assert "| agnostic | recovery-rl | 2 | 2.0 ± 2.8 | 2.5 ± 0.7 | 1.25 | 1.50 ± 0.71 |" in text
    assert "| agnostic | sac | 1 | 0.0 ± 0.0 | 5.0 ± 0.0 | - | 5.00 ± 0.00 |" in text
    verdict, claim = rep.claim_training_cost({"sweep": rep._csv(out, "summary.csv")})
    assert verdict == rep.UNTESTED and "recovery-rl trials" in claim


def test_report_of_one_learner_is_unchanged(tmp_path):
    """An older summary.csv (no learner column) and a new one of one learner give the same
    per-config table, without a learner column or the side-by-side table."""
    cols = ["config", "seeds", "successes_mean", "successes_sd"]
    for extra in ([], ["learner"]):
        d = tmp_path / f"s{len(extra)}"
        d.mkdir()
        with open(d / "summary.csv", "w", newline="") as f:
            w = csv.DictWriter(f, [*extra, *cols])
            w.writeheader()
            for c in ("eb8", "agnostic"):
                w.writerow({"config": c, "seeds": 2, "successes_mean": 3, "successes_sd": 1,
                            **dict.fromkeys(extra, "recovery-rl")})  # fmt: skip
        lines = rep._sweep_section(rep._csv(d, "summary.csv"))
        assert lines[2].startswith("| config | seeds | successes |")
        assert lines[4].startswith("| agnostic | 2 | 3.0 ± 1.0 |")
        assert not any("side by side" in line for line in lines)


def test_model_test_table_tells_learners_apart():
    def run(learner, config, seed, successes):
        return {"learner": learner, "config": config, "seed": seed, "successes": successes,
                "violations_force": 1, "violations_tank": 0, "violations_flow": 0}  # fmt: skip

    rows = model_test_table(
        [run("recovery-rl", "agnostic", 0, 5), run("sac", "agnostic", 0, 9),
         run("recovery-rl", "agnostic", 1, 7)], episodes=10,
    )  # fmt: skip
    assert [(r["learner"], r["config"], r["seeds"]) for r in rows] == [
        ("recovery-rl", "agnostic", 2),
        ("sac", "agnostic", 1),
    ]
    md = model_test_markdown([{k: str(v) for k, v in r.items()} for r in rows])
    assert "| run | learner | seeds |" in md[2] and "| agnostic | sac | 1 |" in md[5]
    # One learner: the paper's table as before.
    md = model_test_markdown([{k: str(v) for k, v in rows[0].items()}])
    assert "| run | seeds |" in md[2] and "| agnostic | 2 |" in md[4]


def test_a_finished_trial_of_what_auto_stands_for_is_kept(tmp_path):
    """--offline-replay auto resumes a trial recorded with the value auto resolves to (both
    when pre-training), and refuses one recorded with another value."""
    sc = _sc(tmp_path, configs="agnostic", seeds="0", trial=TrainConfig(rerun="none"))
    assert sc.trial.offline_kept == "both"
    params = _plan(sc)[0].params
    marker = tmp_path / "out" / "agnostic" / "seed0" / "trial.json"
    marker.parent.mkdir(parents=True)
    done = {"successes": 3, "episodes": 9}
    for recorded in ("both", "auto"):
        marker.write_text(json.dumps({**done, "params": {**params, "offline_replay": recorded}}))
        (t,) = _plan(sc)
        assert t.record is not None and t.cfg is None  # finished: skipped
    marker.write_text(json.dumps({"params": {**params, "offline_replay": "risk"}}))
    with pytest.raises(ValueError, match="offline-replay='risk'"):
        _plan(sc)
    # Without pre-training auto stands for none, so a trial that kept both is another run.
    marker.write_text(json.dumps({"params": {**params, "offline_replay": "both"}}))
    with pytest.raises(ValueError, match="offline-replay='both'"):
        _plan(_sc(tmp_path, configs="agnostic", seeds="0"))


def test_env_steps_for_gives_some_configs_their_own_length(tmp_path):
    sc = _sc(tmp_path, configs="agnostic,eb4", seeds="0-1", env_steps_for="eb4=250")
    trials = _plan(sc)
    steps = {(t.config, t.seed): (t.cfg.env_steps, t.params["env_steps"]) for t in trials}
    assert steps == {
        ("agnostic", 0): (100, 100),
        ("agnostic", 1): (100, 100),
        ("eb4", 0): (250, 250),
        ("eb4", 1): (250, 250),
    }
    # A finished eb4 trial of the sweep's length is kept; one of the common length is another run.
    params = next(t.params for t in trials if t.config == "eb4")
    marker = tmp_path / "out" / "eb4" / "seed0" / "trial.json"
    marker.parent.mkdir(parents=True)
    marker.write_text(json.dumps({"successes": 1, "episodes": 2, "params": params}))
    kept = {t.seed: t.cfg for t in _plan(sc) if t.config == "eb4"}
    assert kept[0] is None and kept[1] is not None
    marker.write_text(json.dumps({"params": {**params, "env_steps": 100}}))
    with pytest.raises(ValueError, match="env-steps=100"):
        _plan(sc)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("eb4", "entry 'eb4' must be CONFIG=STEPS"),
        ("eb4=0", "entry 'eb4=0'"),
        ("eb4=many", "entry 'eb4=many'"),
        ("eb8=300", "names ['eb8'], which are not among --configs"),
    ],
)
def test_bad_env_steps_for_names_the_entry(tmp_path, value, message):
    with pytest.raises(ValueError) as e:
        _sc(tmp_path, configs="agnostic,eb4", seeds="0", env_steps_for=value).validate()
    assert message in str(e.value)


def test_report_settings_name_each_value_with_its_configs(tmp_path):
    """A sweep whose configs train for different lengths (--env-steps-for): the report's
    settings table gives each length with the configs that have it."""
    params = _plan(_sc(tmp_path, configs="agnostic,eb4", seeds="0", env_steps_for="eb4=250"))
    for t in params:
        t.dir.mkdir(parents=True)
        (t.dir / "trial.json").write_text(json.dumps({"config": t.config, "params": t.params}))
    lines = rep._settings_section(rep._trial_params(tmp_path / "out"))
    assert "each value with its configs" in lines[0]
    row = next(line for line in lines if "env steps per trial" in line)
    assert "100 (agnostic); 250 (eb4)" in row
    assert any("energy cost per joule" in line and "| unset |" in line for line in lines)


def test_an_unset_energy_cost_matches_a_checkpoint_of_what_it_resolves_to(tmp_path):
    """A checkpoint records the resolved energy cost (eb4: 200 / 4 J = 50); a sweep that leaves
    it unset resumes that run, and refuses one trained at another cost."""
    sc = _sc(tmp_path, configs="eb4", seeds="0")
    (t,) = _plan(sc)
    assert t.params["energy_cost"] is None
    same = {"energy_cost": (None, sc.trial.replace(config="eb4").effective_energy_cost)}
    sweep_plan._check_params(t.dir, {"energy_cost": 50.0}, t.params, same)
    with pytest.raises(ValueError, match=r"energy-cost=25\.0"):
        sweep_plan._check_params(t.dir, {"energy_cost": 25.0}, t.params, same)


def test_training_cost_compares_rates_when_configs_trained_for_different_lengths():
    """Claim 4 with eb4 trained 35,000 steps and eb8 20,000: eb4's 250 successes are fewer
    per step than eb8's 180, so the tighter config still costs successes."""
    rows = [
        {"config": "agnostic", "successes_mean": "360", rep.STEPS_KEY: "20000"},
        {"config": "eb4", "successes_mean": "250", rep.STEPS_KEY: "35000"},
        {"config": "eb8", "successes_mean": "180", rep.STEPS_KEY: "20000"},
    ]
    steps = {"agnostic": 20000, "eb4": 35000, "eb8": 20000}
    trials = [
        {"config": c, "successes": str(m + d), "env_steps_done": str(steps[c])}
        for c, m in (("agnostic", 360), ("eb4", 250), ("eb8", 180))
        for d in (-2, 0, 2)
    ]
    verdict, text = training_claims._training_cost(rows, trials)
    assert verdict == rep.HOLDS and "successes per 1,000 env steps" in text
    assert "in 3 of 3 pairs" in text and "over 3 seeds per config" in text
    assert "eb4 7.1" in text and "eb4 35000" in text
    # The same counts over equal lengths: eb4 has more than eb8, so the claim does not hold.
    same = [{**r, rep.STEPS_KEY: "20000"} for r in rows]
    even = [{**t, "env_steps_done": "20000"} for t in trials]
    verdict, text = training_claims._training_cost(same, even)
    assert verdict == rep.FAILS and "eb4 250.0 vs eb8 180.0: P(eb8 > eb4) 0 [0, 0]" in text
    # Without the seeds' values there is no interval.
    assert training_claims._training_cost(rows)[0] == rep.INCONCLUSIVE


def test_a_grid_gives_every_trial_once_per_combination(tmp_path):
    """--grid eps_risk=0.5,0.8;cost_limit=0,5: four points, each its own directory and
    trial config, named by its values."""
    sc = _sc(tmp_path, configs="agnostic", seeds="0", grid="eps_risk=0.5,0.8; cost_limit=0,5")
    points = sc.grid_points()
    assert points == [
        {"eps_risk": 0.5, "cost_limit": 0.0}, {"eps_risk": 0.5, "cost_limit": 5.0},
        {"eps_risk": 0.8, "cost_limit": 0.0}, {"eps_risk": 0.8, "cost_limit": 5.0},
    ]  # fmt: skip
    trials = _plan(sc)
    out = Path(sc.out).resolve()
    assert [t.dir.relative_to(out).as_posix() for t in trials] == [
        f"eps_risk={e},cost_limit={c}/agnostic/seed0" for e in (0.5, 0.8) for c in (0.0, 5.0)
    ]
    for t, p in zip(trials, points, strict=True):
        assert (t.cfg.eps_risk, t.cfg.cost_limit) == (p["eps_risk"], p["cost_limit"])
        assert t.params["eps_risk"] == p["eps_risk"] and t.variant == SweepConfig.variant(p)
    units = sweeps.learner_units(trials, seeds_per_learner=5)
    assert [len(u) for u in units] == [1, 1, 1, 1]  # a grid point never shares a learner
    assert _sc(tmp_path).grid_points() == [{}]


def test_a_variant_names_the_papers_settings(tmp_path):
    """--grid variant=default,paper-faithful: the paper's method beside the defaults, each in
    a directory of its name, the paper-faithful trials with the paper's settings."""
    sc = _sc(tmp_path, configs="eb8", seeds="0", grid="variant=default,paper-faithful")
    trials = _plan(sc)
    out = Path(sc.out).resolve()
    assert [t.dir.relative_to(out).as_posix() for t in trials] == [
        "default/eb8/seed0", "paper-faithful/eb8/seed0",
    ]  # fmt: skip
    default, paper = (t.cfg for t in trials)
    assert (default.risk_state, default.risk_cost, default.reward) == (
        "wrench+position", "force", "progress",
    )  # fmt: skip
    assert (paper.risk_state, paper.risk_cost, paper.reward) == ("wrench", "enforced", "distance")
    assert (paper.energy_cost, paper.budget_margin) == (0.0, 0.0)
    assert [t.variant for t in trials] == ["default", "paper-faithful"]
    with_grid = _sc(tmp_path, grid="variant=paper-faithful;eps_risk=0.5,0.8").grid_points()
    assert [SweepConfig.variant(p) for p in with_grid] == [
        "paper-faithful,eps_risk=0.5", "paper-faithful,eps_risk=0.8",
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        ("variant=paper", "expected distinct names among default, paper-faithful"),
        ("variant=paper-faithful;reward=progress", "varies reward, which variant"),
        ("eps_risk", "must be OPTION=V1,V2"),
        ("seed=1,2", "not a training option a grid can vary"),
        ("learner=sac", "not a training option a grid can vary"),
        ("eps_risk=0.5;eps_risk=0.6", "names 'eps_risk' twice"),
        ("eps_risk=a,b", "must be float"),
        ("eps_risk=0.5,0.5", "repeats a value"),
        ("eps_risk=1.5", "eps.risk"),
        ("reward=progress,fast", "must be one of"),
    ],
)
def test_a_bad_grid_names_its_entry(tmp_path, grid, message):
    with pytest.raises(ValueError, match=message):
        _sc(tmp_path, grid=grid).validate()


@pytest.mark.parametrize("logger", ["wandb", "mlflow"])
def test_a_logger_whose_package_is_missing_is_refused_before_any_work(tmp_path, logger):
    import importlib.util

    if importlib.util.find_spec(logger) is not None:
        pytest.skip(f"{logger} is installed here")
    with pytest.raises(ValueError, match=f"pip install {logger}"):
        _sc(tmp_path, logger=logger).validate()
    with pytest.raises(ValueError, match="must be one of none, wandb, mlflow"):
        _sc(tmp_path, logger="tensorboard").validate()


def test_training_cost_compares_counts_at_the_common_length_where_the_sweep_has_them():
    """The same sweep with its cumulative counts: eb4 succeeded mostly after 20,000 steps, so
    within the first 20,000 it has fewer than eb8 (the claim holds), although per 1,000 steps
    of its whole trial it would have more."""
    rows = [
        {"config": "eb4", "successes_mean": "400", rep.STEPS_KEY: "35000"},
        {"config": "eb8", "successes_mean": "180", rep.STEPS_KEY: "20000"},
    ]
    steps = {"eb4": 35000, "eb8": 20000}
    trials = [{"learner": "recovery-rl", "config": c, "seed": str(s), "successes": str(n),
               "env_steps_done": str(steps[c])}
              for c, n in (("eb4", 400), ("eb8", 180)) for s in range(3)]  # fmt: skip
    per_k = training_claims._training_cost(rows, trials)
    assert per_k[0] == rep.FAILS and "per 1,000 env steps" in per_k[1]  # 11.4 > 9.0

    def counts(config, seed, at_20k, end):
        last = steps[config]
        return [{"learner": "recovery-rl", "variant": "", "config": config, "seed": str(seed),
                 "env_steps": str(m), "successes": str(at_20k if m <= 20000 else end)}
                for m in range(10000, last + 1, 10000 if last == 20000 else 5000)]  # fmt: skip

    table = [
        r for s in range(3) for r in counts("eb4", s, 50 + s, 400) + counts("eb8", s, 180, 180)
    ]
    verdict, text = training_claims._training_cost(rows, trials, table)
    assert verdict == rep.HOLDS and "successes in the first 20,000 env steps" in text
    assert "eb4 51.0" in text and "eb8 180.0" in text
    # A trial without counts (eb8 seed 2): back to rates, with their words.
    partial = [r for r in table if (r["config"], r["seed"]) != ("eb8", "2")]
    verdict, text = training_claims._training_cost(rows, trials, partial)
    assert verdict == rep.FAILS and "per 1,000 env steps" in text


def test_training_counts_add_up_the_episodes_at_every_mark(tmp_path):
    import json

    from training.sweep_plan import training_counts

    eps = [(80, True, False), (150, False, True), (200, True, False), (420, True, True)]
    lines = [json.dumps({"kind": "train", "env_steps": 100})]  # other rows are left out
    lines += [
        json.dumps({"kind": "episode", "env_steps": s, "success": w, "violation_force": f,
                    "violation_tank": False, "violation_flow": f})
        for s, w, f in eps
    ]  # fmt: skip
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n{broken\n")
    got = training_counts(tmp_path, every=100)
    assert [r["env_steps"] for r in got] == [100, 200, 300, 400, 500]
    assert [r["successes"] for r in got] == [1, 2, 2, 2, 3]
    assert [r["violations_force"] for r in got] == [0, 1, 1, 1, 2]
    assert got[-1]["episodes"] == 4 and got[-1]["violations_tank"] == 0
    assert training_counts(tmp_path / "none") == []
