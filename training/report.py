"""The results report (``docs/results/README.md`` style), built from the evaluation CSVs only.

Inputs (each optional; a missing one makes its section say so and its claims "not tested"):

* ``SWEEP/summary.csv`` (``passive-rl sweep``): training successes and violations per config
  (and learner: a sweep of ``--learners`` shows its learners side by side, with the violations
  per success and the energy drain per episode);
* ``COMPARISON/summary.csv``: a second sweep (``passive-rl reproduce``: plain SAC) whose
  violations per success are set beside the first sweep's on the configs both trained;
* ``MODEL_TEST/model_test.csv`` (``passive-rl evaluate model-test``; runs of several learners
  are told apart by its ``learner`` column);
* ``DEPLOY/deploy_summary.csv`` and its figures (``passive-rl evaluate deploy``);
* ``run_info.json`` next to the evaluation CSVs (their command lines and library versions) and,
  where given, a commands file (one command per line, as ``passive-rl reproduce`` writes).

Every number in the report is read from those files; nothing is typed in by hand. The claims'
verdicts (holds / does not hold / inconclusive / not tested) are computed from the same numbers
(`training.report_claims`, which names the rule of each).

Config names are ordered with ``maze.config.config_order`` (each self-adaptive config right
after its fixed twin) in the sweep table and the claims' texts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

from maze.config import VIOLATION_TYPES, config_order
from training.comparison_tables import SOURCE_KEY, arm_name, comparison_intervals_markdown
from training.config import LEARNERS, TrainConfig, learner_name
from training.deployment_tables import deploy_markdown
from training.eval_files import Dirs, input_dirs, read_csv, read_run_info, versions
from training.model_test import model_test_markdown
from training.paper import beside_paper_markdown, paper_faithful_markdown
from training.report_claims import (
    AWARE_CONFIGS,
    CLAIMS,
    SIMILAR_SUCCESS,
    claim_agnostic_flow,
    claim_aware_drain,
    claim_layer_safe,
)
from training.stats import markdown_table
from training.training_claims import (
    claim_training_cost,
    one_learner,
    sweep_learners,
    tighter,
    with_env_steps,
)
from training.verdicts import FAILS, HOLDS, INCONCLUSIVE, STEPS_KEY, UNTESTED, number

__all__ = [
    "AWARE_CONFIGS",
    "CLAIMS",
    "FAILS",
    "HOLDS",
    "INCONCLUSIVE",
    "SIMILAR_SUCCESS",
    "STEPS_KEY",
    "UNTESTED",
    "build_report",
    "claim_agnostic_flow",
    "claim_aware_drain",
    "claim_layer_safe",
    "claim_training_cost",
    "tighter",
]

#: The libraries whose versions the report sets side by side (at evaluation, at report time).
VERSION_KEYS = ("python", "torch", "mujoco", "ray")
#: The key under which `_trial_params` keeps each trial's config beside its parameters.
CONFIG_KEY = "_config"


def _csv(spec: Dirs, name: str) -> list[dict[str, str]] | None:
    """The rows of the file `name` in every directory of `spec` that has it, one after the
    other (None where none has it)."""
    tables = [read_csv(d / name) for d in input_dirs(spec) if (d / name).is_file()]
    return [r for t in tables for r in t] if tables else None


def _tagged_csv(spec: Dirs, name: str) -> list[dict[str, str]] | None:
    """`_csv` with each row tagged with its directory's name among the others (`_label`),
    so that two sweeps of one learner (e.g. plain SAC with and without offline data) stay
    apart."""
    dirs = input_dirs(spec)
    rows = [
        {**r, SOURCE_KEY: _label(d, dirs)}
        for d in dirs
        if (d / name).is_file()
        for r in read_csv(d / name)
    ]
    return rows or None


def _run_info(spec: Dirs) -> dict[str, Any] | None:
    """The run info of the first directory of `spec` that has a readable one."""
    return next((i for d in input_dirs(spec) if (i := read_run_info(d)) is not None), None)


def _label(d: Path, dirs: list[Path]) -> str:
    """A directory's name among several: its own where no other has it, else its parent's, and
    the parent's for the breadth's layout ``<name>/sweep`` too."""
    unique = [x.name for x in dirs].count(d.name) == 1
    return d.name if unique and d.name != "sweep" else d.parent.name


def _figure(report_dir: Path, spec: Dirs, name: str, alt: str) -> list[str]:
    """A figure of the input: the image of one directory; for several, one line of links to
    each directory's figure (a page of 8 copies of one plot reads worse than the links)."""
    dirs = [d for d in input_dirs(spec) if (d / name).is_file()]
    if not dirs:
        return []
    rels = [Path(os.path.relpath(d / name, report_dir)).as_posix() for d in dirs]
    if len(input_dirs(spec)) == 1:
        return [f"![{alt}]({rels[0]})", ""]
    all_dirs = input_dirs(spec)
    links = ", ".join(f"[{_label(d, all_dirs)}]({r})" for d, r in zip(dirs, rels, strict=True))
    return [f"Figure, {alt}, per run: {links}.", ""]


def _mean_sd(r: dict[str, str], stem: str, digits: int = 1) -> str:
    mean, sd = number(r.get(stem + "_mean")), number(r.get(stem + "_sd"))
    return "-" if math.isnan(mean) else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _sweep_section(sweep: list[dict[str, str]] | None) -> list[str]:
    if not sweep:
        return ["No sweep table found.", ""]
    learners = sweep_learners(sweep)
    several = len(learners) > 1
    header = ["config", *(["learner"] if several else []), "seeds", "successes"]
    header += [*(f"{k} viol." for k in VIOLATION_TYPES), "success / violation ratio"]
    rows = []
    order = {c: i for i, c in enumerate(config_order(r["config"] for r in sweep))}

    def key(r: dict[str, str]) -> tuple[int, int]:
        return order[r["config"]], learners.index(r["learner"]) if several else 0

    ordered = sorted(sweep, key=key)
    for r in ordered:
        row = [r["config"], *([r["learner"]] if several else []), r.get("seeds", "")]
        for stem in ("successes", *(f"violations_{k}" for k in VIOLATION_TYPES)):
            row.append(f"{number(r.get(stem + '_mean')):.1f} ± {number(r.get(stem + '_sd')):.1f}")
        row.append(
            f"{number(r.get('success_violation_ratio_mean')):.3f} ± "
            f"{number(r.get('success_violation_ratio_sd')):.3f}"
        )
        rows.append(row)
    out = [
        f"Per config{' and learner' if several else ''}, mean ± sd over seeds of the training "
        "episodes' successes and episodes with each violation type.",
        "",
        *markdown_table(header, rows),
        "",
    ]
    if several:
        out += _learners_section(ordered, learners)
    return out


def _learners_section(rows: list[dict[str, str]], learners: list[str]) -> list[str]:
    """The learners side by side, per config: successes, episodes an enforced violation ended,
    violations per success and the energy drain per episode."""
    cells = []
    for r in rows:
        per = number(r.get("violations_per_success"))
        cells.append(
            [
                r["config"],
                r["learner"],
                r.get("seeds", ""),
                _mean_sd(r, "successes"),
                _mean_sd(r, "terminal_violations"),
                "-" if math.isnan(per) else f"{per:.2f}",
                _mean_sd(r, "energy_per_episode", 2),
            ]
        )
    header = ["config", "learner", "seeds", "successes", "training violations"]
    header += ["violations per success", "energy drain per episode [J]"]
    return [
        f"The learners side by side ({', '.join(learners)}), per config: training successes "
        "and training violations (episodes an enforced violation ended), mean ± sd over seeds; "
        "violations per success over all seeds ('-': no success); energy drain per episode "
        "(energy used from the tank, mean over the training episodes), mean ± sd over seeds.",
        "",
        *markdown_table(header, cells),
        "",
    ]


def _comparison_section(
    sweep: list[dict[str, str]] | None, comparison: list[dict[str, str]] | None
) -> list[str]:
    """The sweep's learner next to each learner of the comparison sweeps (e.g. plain SAC, with
    and without offline data, and SAC-Lagrangian) on the configs both trained, with a verdict
    per config and learner on the violations per success."""
    if not comparison:
        return ["No comparison sweep table found.", ""]
    theirs: dict[str, list[dict[str, str]]] = {}
    for r in comparison:
        theirs.setdefault(r["config"], []).append(r)
    ours = {r["config"]: r for r in one_learner(sweep or [])[0] if r["config"] in theirs}
    if not ours:
        return [f"The sweep has none of the comparison's configs ({sorted(theirs)}).", ""]
    several = len({r.get(SOURCE_KEY) for r in comparison}) > 1
    rows, verdicts = [], []
    for c in config_order(ours):
        a = {"learner": "recovery-rl", **ours[c]}
        rows.append(a)
        va = number(a.get("violations_per_success"))
        for r in theirs[c]:
            b = {**r, "learner": arm_name(r, several)}
            rows.append(b)
            vb = number(b.get("violations_per_success"))
            fewer = not math.isnan(va) and (math.isnan(vb) or va < vb)
            verdicts.append(
                f"{c}: {a['learner']} {'-' if math.isnan(va) else f'{va:.2f}'} against "
                f"{b['learner']} {'-' if math.isnan(vb) else f'{vb:.2f}'} violations per "
                f"success ({'fewer' if fewer else 'not fewer'})"
            )
    learners = list(dict.fromkeys(r["learner"] for r in rows))
    return [*_learners_section(rows, learners), "; ".join(verdicts) + ".", ""]


def _trial_params(sweep_dir: Dirs) -> list[dict[str, Any]]:
    """The parameters of every finished sweep trial (``<config>/seed<k>/trial.json``, or
    ``<learner>/<config>/seed<k>/trial.json`` in a sweep of several learners), as settings of
    `TrainConfig`: the learner read by `learner_name`, keys it no longer has (an older
    marker's) left out, so that old and new markers of one setup compare equal."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    params = []
    markers: list[Path] = []
    for d in input_dirs(sweep_dir):
        markers += sorted([*d.glob("*/seed*/trial.json"), *d.glob("*/*/seed*/trial.json")])
    for marker in markers:
        try:
            rec = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("params"), dict):
            # The config is a run field, not a parameter: kept beside them for the table.
            p = rec["params"]
            params.append(
                {
                    **{k: v for k, v in p.items() if k in known},
                    "learner": learner_name(p),
                    CONFIG_KEY: rec.get("config", marker.parent.parent.name),
                }
            )
    return params


def _settings_section(params: list[dict[str, Any]]) -> list[str]:
    """How the sweep's agents were trained, from the trial markers."""
    if not params:
        return []
    by_learner: dict[str, dict[str, Any]] = {}
    for p in params:
        by_learner.setdefault(p["learner"], p)
    first = params[0]
    own = ("learner", CONFIG_KEY)  # what differs between the learners of one sweep
    same = all(
        {k: v for k, v in p.items() if k not in own}
        == {k: v for k, v in first.items() if k not in own}
        for p in params
    )
    if len(by_learner) == 1:
        rows = [["agent", _agent(first)]]
    else:
        names = sorted(
            by_learner, key=lambda n: (LEARNERS.index(n) if n in LEARNERS else len(LEARNERS), n)
        )
        rows = [[f"agent ({n})", _agent(by_learner[n])] for n in names]
    labels = {
        "env_steps": "env steps per trial",
        "updates_per_step": "updates per env step",
        "warmup": "env steps before the first update",
        "random_warmup": "uniform random env steps first",
        "max_steps": "episode time limit (env steps of 0.1 s)",
        "tank_mode": "tank mode in training",
        "reward": "reward form",
        "risk_cost": "safety critic's cost (Recovery RL only)",
        "energy_cost": "energy cost per joule (unset: 200 / enforced budget)",
        "flow_cost": "flow cost at the flow limit (unset: 10 where one is enforced)",
        "budget_margin": "share of an enforced budget training may not use",
        "pretrain_updates": "offline pre-training updates (Recovery RL only)",
    }
    rows += [
        [label, _setting(params, k)] for k, label in labels.items() if any(k in p for p in params)
    ]
    note = "" if same else " (where the trials differ, each value with its configs)"
    return [
        f"{len(params)} trials, all with these settings{note}:",
        "",
        *markdown_table(["setting", "value"], rows),
        "",
    ]


def _setting(params: list[dict[str, Any]], key: str) -> str:
    """One setting over the trials: its value, or each value with the configs that have it."""
    by_value: dict[str, list[str]] = {}
    for p in params:
        value = p.get(key)
        # A trial from before the option has no value for it: it trained as the option's
        # first default did (the paper's, for the reward terms).
        shown = "not recorded" if key not in p else "unset" if value is None else f"{value}"
        configs = by_value.setdefault(shown, [])
        if p.get(CONFIG_KEY) not in configs:
            configs.append(str(p.get(CONFIG_KEY)))
    if len(by_value) == 1:
        return next(iter(by_value))
    return "; ".join(f"{v} ({', '.join(c)})" for v, c in by_value.items())


def _agent(p: dict[str, Any]) -> str:
    """What a trial's parameters train, in words."""
    learner = learner_name(p)
    if learner == "sac":
        return "plain SAC (`--learner sac`: no safety critic, no recovery policy)"
    if learner == "sac-lag":
        return (
            "SAC-Lagrangian (`--learner sac-lag`): a cost critic and a PID Lagrange multiplier "
            f"per enforced constraint, cost limit {p.get('cost_limit', 0.0)}, PID gains "
            f"{p.get('lagrange_kp', 1.0)}, {p.get('lagrange_ki', 0.1)}, "
            f"{p.get('lagrange_kd', 0.0)}"
        )
    return (
        f"Recovery RL: SAC + safety critic + recovery policy, risk state "
        f"`{p.get('risk_state', 'wrench')}`, eps_risk {p.get('eps_risk', 0.65)}"
    )


def _commit() -> str | None:
    """The checkout's commit (``+``: with local changes outside docs/, where reports go), if
    this is a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root,
                              capture_output=True, text=True, timeout=10, check=True)  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":(exclude)docs"],
                               cwd=root, capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def _times(commands_file: str | Path | None) -> list[dict[str, Any]]:
    if commands_file is None:
        return []
    path = Path(commands_file).with_name("stage_times.json")
    try:
        times = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    return [t for t in times if isinstance(t, dict) and "stage" in t and "seconds" in t]


def _times_section(times: list[dict[str, Any]]) -> list[str]:
    """Wall time per stage (summed over resumed runs of a stage) and in all."""
    if not times:
        return []
    per: dict[str, float] = {}
    for t in times:
        per[t["stage"]] = per.get(t["stage"], 0.0) + float(t["seconds"])
    rows = [[stage, f"{sec / 60:.1f}"] for stage, sec in per.items()]
    rows.append(["**all stages**", f"**{sum(per.values()) / 60:.1f}**"])
    return [
        "Wall time of each stage (`stage_times.json`, written by `passive-rl reproduce`; a stage "
        "that found trials already finished, from an earlier run of the same command or of a "
        "`passive-rl sweep` with the same options, counts only the time it ran itself):",
        "",
        *markdown_table(["stage", "minutes"], rows),
        "",
    ]


def build_report(
    path: str | Path,
    sweep_dir: Dirs = None,
    model_test_dir: Dirs = None,
    deploy_dir: Dirs = None,
    commands_file: str | Path | None = None,
    comparison_dir: Dirs = None,
    efficiency_dir: Dirs = None,
    paper_faithful_dir: str | Path | None = None,
    shaping_dir: Dirs = None,
) -> Path:
    """Write the report to `path` from the CSVs in the given directories (`comparison_dir`: a
    second sweep, e.g. plain SAC, set beside the first; `efficiency_dir`: the efficiency
    experiment, `training.efficiency`, which claim 3 then reads); returns the path. Each input
    takes several directories (`Dirs`: e.g. one per config), whose tables are read as one.
    `paper_faithful_dir` holds ``sweep/``, ``model-test/`` and ``deploy/`` of the paper's own
    settings (``--grid variant=paper-faithful``), set beside the defaults. `shaping_dir`: the
    efficiency runs of the 2 x 2 of constraint and reward shaping (`training.shaping`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    report_dir = path.parent.resolve()
    sweep = with_env_steps(_csv(sweep_dir, "summary.csv"), _csv(sweep_dir, "trials.csv"))
    model_test = _csv(model_test_dir, "model_test.csv")
    deploy = _csv(deploy_dir, "deploy_summary.csv")
    infos = {
        "model-test": _run_info(model_test_dir),
        "deploy": _run_info(deploy_dir),
    }

    out = [
        "# Results: passivity-centric safe RL on the maze",
        "",
        "Generated by `passive-rl evaluate report` (training/report.py) from the CSV files "
        "of the runs below; every number here is read from them.",
        "",
    ]
    out += _provenance_section(commands_file, infos)
    out += _training_section(report_dir, sweep_dir, sweep, comparison_dir)
    model_test_runs = _csv(model_test_dir, "model_test_runs.csv")
    out += ["## Model test (the paper's Table 3)", ""]
    out += (model_test_markdown(model_test) if model_test else ["No model-test table found."]) + [
        ""
    ]
    if model_test:
        out += [
            "### Beside the paper's Table 3",
            "",
            *beside_paper_markdown(model_test, model_test_runs),
        ]
    out += _deploy_section(report_dir, deploy_dir, deploy, infos["deploy"])
    if paper_faithful_dir is not None:
        pf = Path(paper_faithful_dir)
        out += ["## The paper's own settings beside the defaults", ""]
        out += paper_faithful_markdown(
            {
                "trials": _csv(sweep_dir, "trials.csv"),
                "model_test_runs": model_test_runs,
                "deploy_runs": _csv(deploy_dir, "deploy_runs.csv"),
            },
            {
                "trials": _csv(pf / "sweep", "trials.csv"),
                "model_test_runs": _csv(pf / "model-test", "model_test_runs.csv"),
                "deploy_runs": _csv(pf / "deploy", "deploy_runs.csv"),
            },
        )
    out += _efficiency_section(report_dir, efficiency_dir, shaping_dir)
    out += _claims_section(
        {
            "deploy": deploy,
            "deploy_runs": _csv(deploy_dir, "deploy_runs.csv"),
            "sweep": sweep,
            "trials": _csv(sweep_dir, "trials.csv"),
            "counts": _csv(sweep_dir, "counts.csv"),
            "model_test_runs": model_test_runs,
            "efficiency_claims": _csv(efficiency_dir, "efficiency_claims.csv"),
            "shaping_effects": _shaping_effects(shaping_dir),
        }
    )
    out += [
        f"Report written {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}.",
        "",
    ]
    path.write_text("\n".join(out), encoding="utf-8")
    return path


def _shaping_effects(shaping_dir: Dirs) -> list[dict[str, Any]] | None:
    """The 2 x 2's effects (`training.shaping.effects`), which claim 3 quotes; None without it."""
    from training.shaping import effects, read_cells

    return None if shaping_dir is None else effects(read_cells(input_dirs(shaping_dir)))


def _efficiency_section(report_dir: Path, efficiency_dir: Dirs, shaping_dir: Dirs) -> list[str]:
    """Claim 3's experiments: the efficiency figure, one deployed episode tick by tick (the
    paper's Fig. 5, ``traces/``), the tank energy of an early and a late training episode
    (``training_energy.png``), each where the efficiency directory holds it, and the 2 x 2 of
    constraint and reward shaping."""
    from training.shaping import shaping_markdown

    out: list[str] = []
    for name, alt in (
        ("efficiency.png", "energy per metre, commanded power and time to exit behind the layer"),
        ("traces/traces.png", "one deployed episode per config, tick by tick (Fig. 5)"),
        ("training_energy.png", "tank energy of an early and a late training episode"),
    ):
        out += _figure(report_dir, efficiency_dir, name, alt)
    for d in input_dirs(efficiency_dir):
        if (d / "efficiency.md").is_file():
            rel = Path(os.path.relpath(d / "efficiency.md", report_dir)).as_posix()
            out += [f"Every figure per config and setting: [{rel}]({rel}).", ""]
    if shaping_dir is not None:
        out += [
            "### Constraint or reward shaping (2 x 2)",
            "",
            *shaping_markdown(input_dirs(shaping_dir)),
            "",
        ]
    if not out:
        return []
    return ["## Efficiency apart from speed (claim 3)", "", *out]


def _provenance_section(
    commands_file: str | Path | None, infos: dict[str, dict[str, Any] | None]
) -> list[str]:
    """How the results were made: the commands, the library versions, the commit and the wall
    time per stage."""
    out = ["## How these results were made", ""]
    commands: list[str] = []
    if commands_file is not None and Path(commands_file).is_file():
        commands = [ln.strip() for ln in Path(commands_file).read_text().splitlines() if ln.strip()]
    else:
        commands = [i["command"] for i in infos.values() if i and "command" in i]
    if commands:
        out += ["```sh", *commands, "```", ""]
    else:
        out += ["No command record found.", ""]

    recorded = next((i["versions"] for i in infos.values() if i and "versions" in i), None)
    now = versions()
    vrows = [[k, (recorded or {}).get(k, "-"), now.get(k, "-")] for k in VERSION_KEYS]
    out += [*markdown_table(["library", "at evaluation", "at report time"], vrows), ""]
    commit = _commit()
    if commit:
        out += [f"Source at report time: commit `{commit}`.", ""]
    out += _times_section(_times(commands_file))
    return out


def _training_section(
    report_dir: Path,
    sweep_dir: Dirs,
    sweep: list[dict[str, str]] | None,
    comparison_dir: Dirs,
) -> list[str]:
    """The training sweep: its settings, its table and figures, and the comparison sweep set
    beside it where there is one."""
    out = ["## Training sweep", "", *_settings_section(_trial_params(sweep_dir))]
    out += _sweep_section(sweep)
    out += _figure(report_dir, sweep_dir, "summary.png", "training sweep")
    out += _figure(report_dir, sweep_dir, "training_curves.png", "training success over steps")
    if comparison_dir is not None:
        comparison = _tagged_csv(comparison_dir, "summary.csv")
        out += ["## Training violations against a comparison learner", ""]
        out += _comparison_section(sweep, comparison)
        out += comparison_intervals_markdown(
            _csv(sweep_dir, "trials.csv"), _tagged_csv(comparison_dir, "trials.csv")
        )
    return out


def _deploy_section(
    report_dir: Path,
    deploy_dir: Dirs,
    deploy: list[dict[str, str]] | None,
    info: dict[str, Any] | None,
) -> list[str]:
    """The deployment table (captioned with its constraints where its run info has them) and
    its figures."""
    out = ["## Deployment with and without the passivity layer", ""]
    if not deploy:
        return [*out, "No deployment table found.", ""]
    args = (info or {}).get("arguments", {})
    env = (
        {"e_up": float(args["budget"]), "edot_low": float(args["flow"])}
        if "budget" in args and "flow" in args
        else None
    )
    out += [*deploy_markdown(deploy, env), ""]
    out += _figure(report_dir, deploy_dir, "deploy_outcomes.png", "successes and violations")
    out += _figure(report_dir, deploy_dir, "energy_progress.png", "tank energy over time")
    out += _figure(report_dir, deploy_dir, "durations.png", "episode durations")
    return out


def _claims_section(data: dict[str, list[dict[str, str]] | None]) -> list[str]:
    """The paper's claims, each with our verdict and the numbers it rests on; `data` holds the
    tables the claims read (`training.verdicts.Tables`)."""
    rows = []
    for i, (claim, _source, fn) in enumerate(CLAIMS, 1):
        verdict, text = fn(data)
        rows.append([i, claim, f"**{verdict}**", text])
    return [
        "## The paper's claims next to ours",
        "",
        *markdown_table(["#", "paper's claim", "ours", "numbers"], rows),
        "",
    ]
