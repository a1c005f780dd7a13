"""The report of a task other than the maze (``passive-rl evaluate report --task peg-in-hole``).

The maze's report (`training.report`) sets every number beside the paper's and decides the
paper's claims; another task has no paper figures, so its report says what was measured:

* the training of every learner and config (the sweep's ``summary.csv``): seeds, episodes,
  successes and violations per episode;
* the model test (``model_test_runs.csv``): successes per seed of the episodes run, pooled with
  a Wilson interval, and per seed (the seed as the unit) the env steps per episode, the energy
  drawn from the tank per episode and the episode's peak contact force;
* the deployment (``deploy_runs.csv``): successes with and without the passivity layer;
* agnostic against every aware config of the same learner: the differences of the model test's
  energy per episode and peak contact force, with bootstrap intervals over the seeds
  (`training.intervals.contrast_interval`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from training.eval_files import Dirs, input_dirs, read_csv, read_run_info
from training.intervals import contrast_interval, wilson
from training.stats import markdown_table, mean_sd

#: Metrics of the agnostic-against-aware comparison: (model_test_runs.csv column, words, unit).
COMPARED = (
    ("mean_energy_used", "energy per episode", "J"),
    ("mean_peak_force_n", "peak contact force", "N"),
    ("mean_steps", "env steps per episode", "steps"),
)


def _rows(dirs: Sequence[Path], name: str) -> list[dict[str, str]]:
    """The rows of `name` in every directory, each learner named apart by its sweep where one
    learner and config come from two sweeps (e.g. plain SAC with and without offline data)."""
    rows: list[dict[str, str]] = []
    for d in dirs:
        if (d / name).is_file():
            rows += [{**r, SOURCE: _source(r, d)} for r in read_csv(d / name)]
    sources: dict[tuple[str, str], set[str]] = {}
    for r in rows:
        sources.setdefault((r["learner"], r["config"]), set()).add(r[SOURCE])
    for r in rows:
        if len(sources[r["learner"], r["config"]]) > 1 and r[SOURCE] != r["learner"]:
            r["learner"] = f"{r['learner']} ({r[SOURCE]})"
    return rows


#: The key of a row's sweep, which tells two sweeps of one learner apart.
SOURCE = "_sweep"


def _source(row: dict[str, str], directory: Path) -> str:
    """A row's sweep: the directory above its run's config directory (``run_dir``:
    SWEEP/<config>/seed<k>), else the table's own directory (a sweep's summary.csv); without
    the ``sweep-`` of its name."""
    parts = Path(row["run_dir"]).parts if row.get("run_dir") else ()
    name = parts[-3] if len(parts) >= 3 else directory.name
    return name.removeprefix("sweep-")


def _groups(rows: list[dict[str, str]]) -> dict[tuple[str, str], list[dict[str, str]]]:
    """Rows by (learner, config), in the order first seen."""
    out: dict[tuple[str, str], list[dict[str, str]]] = {}
    for r in rows:
        out.setdefault((r["learner"], r["config"]), []).append(r)
    return out


def _values(rows: list[dict[str, str]], column: str) -> list[float]:
    """A column's values, without the rows that do not record it (older CSVs)."""
    return [float(r[column]) for r in rows if r.get(column, "") != ""]


def _mean_sd(values: list[float], digits: int = 3) -> str:
    if not values:
        return "not recorded"
    m, sd = mean_sd(values)
    return f"{m:.{digits}g} ± {sd:.2g}"


def _pooled(rows: list[dict[str, str]]) -> str:
    n = sum(int(r["episodes"]) for r in rows)
    k = sum(int(r["successes"]) for r in rows)
    ci = wilson(k, n)
    return f"{k}/{n} [{ci.low:.3f}, {ci.high:.3f}]"


def _training_table(rows: list[dict[str, str]]) -> list[str]:
    body = []
    for r in rows:
        body.append(
            [
                r["learner"],
                r["config"],
                r["seeds"],
                f"{float(r['episodes_mean']):.0f}",
                f"{float(r['success_rate_mean']):.3f}",
                f"{float(r['violations_force_mean']):.3g} / {float(r['violations_tank_mean']):.3g}",
                f"{float(r['energy_per_episode_mean']):.3g}",
            ]
        )
    header = ["learner", "config", "seeds", "episodes per seed", "success rate",
              "force / tank violations per seed", "energy per episode [J]"]  # fmt: skip
    return markdown_table(header, body)


def _model_test_table(groups: dict[tuple[str, str], list[dict[str, str]]]) -> list[str]:
    body = []
    for (learner, config), rows in groups.items():
        viol = " / ".join(
            str(sum(int(r[f"violations_{k}"]) for r in rows)) for k in ("force", "tank")
        )
        body.append(
            [
                learner,
                config,
                len(rows),
                ", ".join(r["successes"] for r in rows),
                _pooled(rows),
                _mean_sd(_values(rows, "mean_steps")),
                _mean_sd(_values(rows, "mean_energy_used")),
                _mean_sd(_values(rows, "mean_peak_force_n")),
                viol,
            ]
        )
    header = ["learner", "config", "seeds", "successes per seed", "pooled [Wilson 95 %]",
              "steps per episode", "energy per episode [J]", "peak contact force [N]",
              "force / tank violations"]  # fmt: skip
    return markdown_table(header, body)


def _deploy_table(groups: dict[tuple[str, str], list[dict[str, str]]]) -> list[str]:
    body = []
    for (learner, config), rows in groups.items():
        cells = [learner, config, len({r["seed"] for r in rows})]
        for mode in ("layer", "no-layer"):
            mine = [r for r in rows if r["mode"] == mode]
            cells.append(_pooled(mine) if mine else "-")
            cells.append(_mean_sd(_values(mine, "mean_peak_force_n")) if mine else "-")
        body.append(cells)
    header = ["learner", "config", "seeds", "with the layer: successes [Wilson]",
              "peak force [N]", "without: successes [Wilson]", "peak force [N]"]  # fmt: skip
    return markdown_table(header, body)


def _comparison_table(groups: dict[tuple[str, str], list[dict[str, str]]]) -> list[str]:
    """Every aware config against agnostic, per learner: aware minus agnostic."""
    body = []
    for (learner, config), rows in groups.items():
        base = groups.get((learner, "agnostic"))
        if config == "agnostic" or base is None:
            continue
        cells: list[str] = [learner, f"{config} - agnostic"]
        for column, _, _ in COMPARED:
            a, b = _values(rows, column), _values(base, column)
            if not a or not b:
                cells.append("not recorded")
                continue
            ci = contrast_interval([a, b], [1.0, -1.0])
            cells.append(
                f"{ci.point:+.3g}"
                + ("" if math.isnan(ci.low) else f" [{ci.low:+.3g}, {ci.high:+.3g}]")
            )
        body.append(cells)
    if not body:
        return ["No learner has agnostic and an aware config side by side."]
    header = ["learner", "difference", *(f"{words} [{unit}]" for _, words, unit in COMPARED)]
    return markdown_table(header, body)


def _deploy_tank(deploys: Sequence[Path]) -> str:
    """The deployment tank's E_up and flow limit, from the deploy runs' `run_info.json`."""
    tanks = set()
    for d in deploys:
        args = (read_run_info(d) or {}).get("arguments", {})
        if args:
            tanks.add(f"E_up {args.get('budget', '?')} J, flow limit {args.get('flow', '?')} W")
    return "; ".join(sorted(tanks)) or "settings not recorded"


def task_report_markdown(
    task: str,
    sweeps: Sequence[Path],
    model_tests: Sequence[Path],
    deploys: Sequence[Path],
    commands: Path | None = None,
) -> list[str]:
    """The report's lines (see the module docstring)."""
    from maze.tasks import task as task_named

    spec = task_named(task)  # an unknown name fails here, naming the tasks
    lines = [f"# {spec.env_id}: {spec.summary}", ""]
    lines += [
        "Generated by `passive-rl evaluate report --task " + task + "` from the CSVs beside it. "
        "Seeds are the unit of every mean ± sd and interval (95 %, stratified bootstrap); "
        "successes are pooled over episodes with Wilson intervals.",
        "",
    ]
    training = _rows(sweeps, "summary.csv")
    if training:
        lines += ["## Training", "", *_training_table(training), ""]
    tests = _groups(_rows(model_tests, "model_test_runs.csv"))
    if tests:
        lines += [
            "## Model test",
            "",
            "Deterministic policy, each seed's run under its own training constraints.",
            "",
            *_model_test_table(tests),
            "",
            "### Aware against agnostic",
            "",
            "The model test's per-seed means, aware config minus agnostic, with 95 % bootstrap "
            "intervals over the seeds: a negative energy or force is the aware policy's saving.",
            "",
            *_comparison_table(tests),
            "",
        ]
    deployed = _groups(_rows(deploys, "deploy_runs.csv"))
    if deployed:
        lines += [
            "## Deployment",
            "",
            f"Every policy behind the deployment tank ({_deploy_tank(deploys)}), with the "
            "passivity layer and without it.",
            "",
            *_deploy_table(deployed),
            "",
        ]
    if commands is not None and commands.is_file():
        lines += ["## Commands", "", "```sh", *commands.read_text().strip().splitlines(), "```"]
    return lines


def build_task_report(
    path: str | Path,
    task: str,
    sweep_dir: Dirs = None,
    model_test_dir: Dirs = None,
    deploy_dir: Dirs = None,
    commands_file: str | Path | None = None,
) -> Path:
    """Write the report of `task` to `path` from the given directories (each may be several,
    comma-separated, read as one table); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = task_report_markdown(
        task,
        input_dirs(sweep_dir),
        input_dirs(model_test_dir),
        input_dirs(deploy_dir),
        Path(commands_file) if commands_file else None,
    )
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path
