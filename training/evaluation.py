"""The paper's model tests and deployment experiments on saved runs, as a library.

`passive-rl evaluate` (services/evaluate.py) is the command line over this module; the report
(`training.report`) reads the CSV files written here.

* Runs (`find_runs`): every directory under a root with a ``checkpoint/meta.json`` (the
  ``train`` / ``sweep`` layout). Its config and seed are the checkpoint's
  ``extra.run.env_config`` / ``extra.run.seed``, else parsed from the path (``<config>/seed<k>``
  as ``sweep`` writes, or ``<config>-s<k>`` as ``train`` does by default); its learner
  (recovery-rl, sac-lag, sac) is ``extra.run.learner``, else read from the agent config.
  A sweep of several learners (``OUT/<learner>/<config>/seed<k>``) gives runs of each.
* Episodes (`run_jobs`): deterministic Recovery RL action selection
  (`actors.evaluation.EvaluationActor`), env reset seeds ``EPISODE_SEED_BASE + i`` for episode i,
  the same for every model and mode, in requests of at most CHUNK episodes spread over Ray
  actors or run in this process.
* `model_test`: every run under its own training constraint settings (its config, tank
  ``monitor``); writes ``model_test.csv`` / ``.md`` (the paper's Table 3, one row per learner
  and config), ``model_test_runs.csv`` and ``episodes.csv``.
* `deploy`: every run without the passivity layer (tank ``monitor``) and with it (tank
  ``filter``) under the deployment constraints (`deploy_config`); writes ``deploy_summary.csv``
  / ``.md``, ``deploy_runs.csv``, ``energy_progress.csv``, ``durations.csv``, ``episodes.csv``
  and their figures (`plot_deploy`).
"""

from __future__ import annotations

import csv
import json
import math
import platform
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from maze.config import VIOLATION_TYPES, ExperimentConfig, config_order
from training.config import LEARNERS, LearnerName, learner_name
from training.stats import markdown_table, mean_sd

#: Env reset seed of test episode 0 (far from the training streams' seeds).
EPISODE_SEED_BASE = 1_000_000
#: Episodes per actor request (small enough to spread a few models over many actors).
CHUNK = 10
#: Deployment modes: name -> tank mode.
MODES = {"no-layer": "monitor", "layer": "filter"}
#: The file every evaluation writes next to its CSVs (command line, versions), which the report
#: quotes.
RUN_INFO = "run_info.json"
#: ``episodes.csv``: one row per test episode.
EPISODE_COLUMNS = (
    "learner",
    "config",
    "seed",
    "mode",
    "tank_mode",
    "episode",
    "episode_seed",
    "success",
    "violation",
    *(f"violation_{k}" for k in VIOLATION_TYPES),
    "steps",
    "duration_s",
    "energy_used",
)
#: ``model_test.csv``: one row per config (the paper's Table 3).
MODEL_TEST_COLUMNS = (
    "learner",
    "config",
    "seeds",
    "seed_list",
    "episodes_per_seed",
    *(f"{k}_violations" for k in VIOLATION_TYPES),
    *(f"{k}_measured" for k in VIOLATION_TYPES),
    "successes_mean",
    "successes_sd",
)
#: ``model_test_runs.csv`` / ``deploy_runs.csv``: one row per run (and mode).
RUN_COLUMNS = (
    "learner",
    "config",
    "seed",
    "mode",
    "episodes",
    "successes",
    *(f"violations_{k}" for k in VIOLATION_TYPES),
    "mean_steps",
    "mean_duration_s",
    "mean_energy_used",
    "drain_rate",
    "run_dir",
)
#: ``deploy_summary.csv``: one row per config and mode.
DEPLOY_COLUMNS = (
    "config",
    "mode",
    "runs",
    "episodes",
    "successes",
    "success_rate",
    "successes_mean",
    "successes_sd",
    *(f"violations_{k}" for k in VIOLATION_TYPES),
    "energy_used_mean",
    "energy_used_sd",
    "duration_mean",
    "drain_rate",
)


# -- runs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One saved run: its experiment config name, its training seed, its directory and the
    learner that trained it."""

    config: str
    seed: int
    dir: Path
    learner: LearnerName = "recovery-rl"

    @property
    def checkpoint(self) -> Path:
        """The run's final checkpoint directory."""
        return self.dir / "checkpoint"


_SEED_DIR = re.compile(r"^seed(\d+)$")
_TRAIN_DIR = re.compile(r"^(.+)-s(\d+)$")


def _from_path(run_dir: Path) -> tuple[str | None, int | None]:
    m = _SEED_DIR.match(run_dir.name)
    if m:
        return run_dir.parent.name, int(m.group(1))
    m = _TRAIN_DIR.match(run_dir.name)
    if m:
        return m.group(1), int(m.group(2))
    return None, None


def find_runs(root: str | Path) -> list[Run]:
    """Every run dir under `root` (see the module docstring), sorted by config and seed."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--runs {root}: not a directory")
    runs = []
    for meta_path in sorted(root.rglob("checkpoint/meta.json")):
        run_dir = meta_path.parent.parent
        if any(part.startswith(".") for part in run_dir.relative_to(root).parts):
            continue  # a checkpoint being written
        meta: Any = {}
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            run_meta = meta.get("extra", {}).get("run", {}) or {}
        except (OSError, ValueError, AttributeError):
            run_meta = {}
        agent = meta.get("config") if isinstance(meta, dict) else None
        p_config, p_seed = _from_path(run_dir)
        config = run_meta.get("env_config", p_config)
        seed = run_meta.get("seed", p_seed)
        if config is None:
            print(f"evaluate: {run_dir}: config unknown, skipped", file=sys.stderr)
            continue
        # The run's own record, else (a checkpoint without one) what its agent config trains.
        learner = learner_name({**(agent if isinstance(agent, dict) else {}), **run_meta})
        runs.append(Run(str(config), int(seed if seed is not None else 0), run_dir, learner))
    if not runs:
        raise ValueError(f"--runs {root}: no run directories with a checkpoint/meta.json")
    return sorted(runs, key=lambda r: (r.config, r.learner, r.seed, str(r.dir)))


def learners_of(runs: Iterable[Run]) -> list[str]:
    """The learners of some runs, in the order recovery-rl, sac-lag, sac (others after)."""
    names: set[str] = {r.learner for r in runs}
    return [n for n in LEARNERS if n in names] + sorted(names - set(LEARNERS))


def select_runs(runs: list[Run], per_config: int, configs: str | None = None) -> list[Run]:
    """Up to `per_config` runs per config and learner (lowest seeds first), configs in
    `configs` order, each config's learners in `learners_of` order."""
    by_config: dict[str, list[Run]] = {}
    for r in runs:
        by_config.setdefault(r.config, []).append(r)
    if configs:
        names = [c.strip() for c in configs.split(",") if c.strip()]
        missing = [c for c in names if c not in by_config]
        if missing:
            raise ValueError(f"--configs: no runs for {missing}; found {sorted(by_config)}")
    else:
        names = config_order(by_config)
    learners = learners_of(runs)
    return [
        r
        for c in names
        for n in learners
        for r in [r for r in by_config[c] if r.learner == n][:per_config]
    ]


# -- running episodes ------------------------------------------------------------------------


def run_jobs(jobs: list[dict[str, Any]], workers: int = 0, local: bool = False) -> list[list[dict]]:
    """Each job: checkpoint, config, tank_mode, seeds, max_steps. Returns their records, in order.

    Jobs are split into requests of at most CHUNK episodes, spread over `workers` Ray actors
    (0: one per free CPU; each with at most one request outstanding) or, with `local`, run in
    this process. Ray: `training.session.ray_session` (an initialised Ray is used as is; else
    ``RAY_ADDRESS`` joins a cluster; else a local Ray starts and stops)."""
    from actors.evaluation import EvaluationActor

    requests = []
    for j, job in enumerate(jobs):
        seeds = list(job["seeds"])
        for i in range(0, len(seeds), CHUNK):
            requests.append((j, {**job, "seeds": seeds[i : i + CHUNK]}))
    results: list[list[dict]] = [[] for _ in jobs]
    if local:
        actor = EvaluationActor()
        for j, req in requests:
            results[j].extend(actor.evaluate(**req))
        return results

    import ray
    from ray.util import ActorPool

    from actors.evaluation import remote_evaluation_actor
    from training.session import ray_session

    with ray_session() as session:
        actors: list[Any] = []
        try:
            # CPUs still free, not the cluster's total: other work may hold some of them.
            free = ray.available_resources().get("CPU", ray.cluster_resources()["CPU"])
            n = min(workers or max(1, int(free)), len(requests))
            Actor = remote_evaluation_actor()
            actors = [Actor.remote() for _ in range(n)]
            pool = ActorPool(actors)
            outs = pool.map(lambda a, r: a.evaluate.remote(**r[1]), requests)
            for (j, _), recs in zip(requests, outs, strict=True):
                results[j].extend(recs)
            return results
        finally:
            if not session.started:  # a Ray this call did not start outlives it: free its CPUs
                for a in actors:
                    ray.kill(a)


def episode_seeds(n: int) -> list[int]:
    """Env reset seeds of test episodes 0 .. n-1 (the same for every model and mode)."""
    return [EPISODE_SEED_BASE + i for i in range(n)]


# -- files -----------------------------------------------------------------------------------


def _fmt(v: Any) -> Any:
    # Booleans as 0/1 and floats to 6 significant digits: short files that read back the same
    # on every platform.
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return v


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    """`rows` as a CSV file with `columns` (other keys left out, a missing one empty)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in columns})


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """A CSV file's rows as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def versions() -> dict[str, str]:
    """Python and the libraries the results depend on (those importable here)."""
    out = {"python": platform.python_version()}
    for name in ("torch", "mujoco", "ray", "numpy", "gymnasium", "matplotlib"):
        try:
            mod = __import__(name)
            out[name] = str(getattr(mod, "__version__", "?"))
        except ImportError:
            out[name] = "not installed"
    return out


def write_run_info(
    out: Path, command: str, arguments: dict[str, Any], runs: list[Run], t0: float
) -> None:
    """``OUT/run_info.json``: the command line that reproduces the evaluation, its arguments,
    the runs evaluated, the library versions and the wall time since `t0` (perf_counter)."""
    info = {
        "command": command,
        "arguments": arguments,
        "runs": [
            {"config": r.config, "seed": r.seed, "learner": r.learner, "dir": str(r.dir)}
            for r in runs
        ],
        "episode_seeds": f"{EPISODE_SEED_BASE} + i",
        "versions": versions(),
        "wall_s": round(time.perf_counter() - t0, 3),
        "finished_unix": time.time(),
    }
    (out / RUN_INFO).write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")


# -- per-episode and per-run rows ------------------------------------------------------------


def episode_rows(run: Run, mode: str, tank_mode: str, records: list[dict]) -> list[dict]:
    """``episodes.csv`` rows of one run's episodes in one mode (EPISODE_COLUMNS)."""
    return [
        {
            "learner": run.learner,
            "config": run.config,
            "seed": run.seed,
            "mode": mode,
            "tank_mode": tank_mode,
            "episode": i,
            "episode_seed": r["seed"],
            **{k: r[k] for k in EPISODE_COLUMNS if k in r and k != "seed"},
        }
        for i, r in enumerate(records)
    ]


def run_row(run: Run, mode: str, records: list[dict]) -> dict[str, Any]:
    """The RUN_COLUMNS row of one run's episodes in one mode (sums and means over episodes)."""
    dur = sum(r["duration_s"] for r in records)
    energy = sum(r["energy_used"] for r in records)
    return {
        "learner": run.learner,
        "config": run.config,
        "seed": run.seed,
        "mode": mode,
        "episodes": len(records),
        "successes": sum(int(r["success"]) for r in records),
        **{
            f"violations_{k}": sum(int(r[f"violation_{k}"]) for r in records)
            for k in VIOLATION_TYPES
        },
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "mean_duration_s": dur / len(records),
        "mean_energy_used": energy / len(records),
        "drain_rate": energy / dur if dur > 0 else math.nan,
        "run_dir": str(run.dir),
    }


# -- model test ------------------------------------------------------------------------------


def model_test(
    runs: list[Run],
    out: Path,
    episodes: int,
    max_steps: int = 200,
    workers: int = 0,
    local: bool = False,
) -> list[str]:
    """Each run under its own training constraints (its config, tank ``monitor``) for
    `episodes` episodes; writes ``episodes.csv``, ``model_test_runs.csv``, ``model_test.csv``
    and ``model_test.md`` to `out`. Returns the Markdown table's lines."""
    seeds = episode_seeds(episodes)
    jobs = [
        {
            "checkpoint": str(r.checkpoint.resolve()),
            "config": r.config,
            "tank_mode": "monitor",
            "seeds": seeds,
            "max_steps": max_steps,
        }
        for r in runs
    ]
    results = run_jobs(jobs, workers, local)

    episode_table = []
    run_rows = []
    for run, recs in zip(runs, results, strict=True):
        episode_table += episode_rows(run, "model-test", "monitor", recs)
        run_rows.append(run_row(run, "model-test", recs))
    rows = model_test_table(run_rows, episodes)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episode_table)
    write_csv(out / "model_test_runs.csv", RUN_COLUMNS, run_rows)
    write_csv(out / "model_test.csv", MODEL_TEST_COLUMNS, rows)
    # The Markdown is made from the CSV as written, so it shows exactly what the report reads.
    md = model_test_markdown(read_csv(out / "model_test.csv"))
    (out / "model_test.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return md


def model_test_table(run_rows: list[dict[str, Any]], episodes: int) -> list[dict[str, Any]]:
    """MODEL_TEST_COLUMNS rows, one per config and learner: violations summed over its runs
    (``-`` where the config does not enforce the constraint), successes mean and sd over runs."""
    rows = []
    learners = list(dict.fromkeys(learner_name(r) for r in run_rows))
    pairs = [
        (config, n)
        for config in config_order(r["config"] for r in run_rows)
        for n in learners
        if any(r["config"] == config and learner_name(r) == n for r in run_rows)
    ]
    for config, learner in pairs:
        mine = [r for r in run_rows if r["config"] == config and learner_name(r) == learner]
        enforced = ExperimentConfig.parse(config).enforce
        mean, sd = mean_sd([r["successes"] for r in mine])
        row: dict[str, Any] = {
            "learner": learner,
            "config": config,
            "seeds": len(mine),
            "seed_list": " ".join(str(r["seed"]) for r in mine),
            "episodes_per_seed": episodes,
            "successes_mean": mean,
            "successes_sd": sd,
        }
        for k in VIOLATION_TYPES:
            n = sum(r[f"violations_{k}"] for r in mine)
            row[f"{k}_measured"] = n
            row[f"{k}_violations"] = n if k in enforced else "-"
        rows.append(row)
    return rows


def model_test_markdown(rows: list[dict[str, str]]) -> list[str]:
    """Table 3 of the paper from model_test.csv rows."""
    if not rows:
        return ["(no model-test rows)"]
    eps = rows[0]["episodes_per_seed"]
    head = [
        f"Model test: {eps} episodes per seed under each run's training constraints; "
        "violations summed over seeds ('-': not enforced), successes mean ± sd over seeds.",
        "",
    ]
    # The learner column only where the runs are of several learners (a sweep of --learners).
    several = len({learner_name(r) for r in rows}) > 1
    body = [
        (
            r["config"],
            *([learner_name(r)] if several else []),
            r["seeds"],
            *(r[f"{k}_violations"] for k in VIOLATION_TYPES),
            f"{float(r['successes_mean']):.1f} ± {float(r['successes_sd']):.1f}",
        )
        for r in rows
    ]
    header = ["run", *(["learner"] if several else []), "seeds"]
    header += ["force viol.", "tank viol.", "flow viol.", "successes (mean ± sd)"]
    return head + markdown_table(header, body)


# -- deployment ------------------------------------------------------------------------------


def deploy_config(budget: float, flow: float) -> dict[str, Any]:
    """The deployment constraints: tank budget `budget` J, flow limit `flow` W, all enforced."""
    return {
        "name": f"deploy-eb{budget:g}-edot{flow:g}",
        "e_up": budget,
        "edot_low": flow,
        "enforce": list(VIOLATION_TYPES),
    }


def deploy(
    runs: list[Run],
    out: Path,
    episodes: int,
    env_config: dict[str, Any],
    max_steps: int = 200,
    bins: int = 20,
    workers: int = 0,
    local: bool = False,
) -> list[str]:
    """Each run in every mode of MODES under `env_config` (`deploy_config`) for `episodes`
    episodes; writes the deployment files and figures (module docstring) to `out`. Returns the
    Markdown table's lines."""
    seeds = episode_seeds(episodes)
    keys = [(r, mode) for r in runs for mode in MODES]
    jobs = [
        {
            "checkpoint": str(r.checkpoint.resolve()),
            "config": env_config,
            "tank_mode": MODES[mode],
            "seeds": seeds,
            "max_steps": max_steps,
        }
        for r, mode in keys
    ]
    results = run_jobs(jobs, workers, local)

    episode_table, run_rows, traces = [], [], []
    for (run, mode), recs in zip(keys, results, strict=True):
        episode_table += episode_rows(run, mode, MODES[mode], recs)
        run_rows.append(run_row(run, mode, recs))
        traces += [(run.config, mode, r["tank_energy"]) for r in recs]
    configs = config_order(r.config for r in runs)
    summary = deploy_summary(run_rows, configs)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episode_table)
    write_csv(out / "deploy_runs.csv", RUN_COLUMNS, run_rows)
    write_csv(out / "deploy_summary.csv", DEPLOY_COLUMNS, summary)

    step_s = 100 * _tick_dt()  # the actors run the env's default 100 ticks per step
    write_csv(
        out / "energy_progress.csv",
        ("config", "mode", "step", "time_s", "episodes", "energy_mean", "energy_sd"),
        energy_progress(traces, configs, step_s),
    )
    write_csv(
        out / "durations.csv",
        ("config", "mode", "bin_lo", "bin_hi", "count"),
        duration_histogram(episode_table, configs, bins),
    )
    md = deploy_markdown(read_csv(out / "deploy_summary.csv"), env_config)
    (out / "deploy_summary.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    plot_deploy(out)
    return md


def _tick_dt() -> float:
    from maze.scene import build_scene

    return float(build_scene().model.opt.timestep)


def deploy_summary(run_rows: list[dict[str, Any]], configs: list[str]) -> list[dict[str, Any]]:
    """DEPLOY_COLUMNS rows, one per config and mode (in `configs` and MODES order)."""
    rows = []
    for config in configs:
        for mode in MODES:
            mine = [r for r in run_rows if r["config"] == config and r["mode"] == mode]
            if not mine:
                continue
            eps = sum(r["episodes"] for r in mine)
            succ = [r["successes"] for r in mine]
            mean, sd = mean_sd(succ)
            e_mean, e_sd = mean_sd([r["mean_energy_used"] for r in mine])
            energy = sum(r["mean_energy_used"] * r["episodes"] for r in mine)
            dur = sum(r["mean_duration_s"] * r["episodes"] for r in mine)
            rows.append(
                {
                    "config": config,
                    "mode": mode,
                    "runs": len(mine),
                    "episodes": eps,
                    "successes": sum(succ),
                    "success_rate": sum(succ) / eps,
                    "successes_mean": mean,
                    "successes_sd": sd,
                    **{
                        f"violations_{k}": sum(r[f"violations_{k}"] for r in mine)
                        for k in VIOLATION_TYPES
                    },
                    "energy_used_mean": e_mean,
                    "energy_used_sd": e_sd,
                    "duration_mean": dur / eps,
                    "drain_rate": energy / dur if dur > 0 else math.nan,
                }
            )
    return rows


def energy_progress(
    traces: list[tuple[str, str, list[float]]], configs: list[str], step_s: float
) -> list[dict[str, Any]]:
    """Per config, mode and step: mean and sd of the tank energy over the episodes still
    running at that step (an episode's trace has steps + 1 values, the first after reset)."""
    rows = []
    for config in configs:
        for mode in MODES:
            mine = [t for c, m, t in traces if c == config and m == mode]
            if not mine:
                continue
            n = max(len(t) for t in mine)
            a = np.full((len(mine), n), np.nan)
            for i, t in enumerate(mine):
                a[i, : len(t)] = t
            for step in range(n):
                col = a[:, step]
                col = col[~np.isnan(col)]
                rows.append(
                    {
                        "config": config,
                        "mode": mode,
                        "step": step,
                        "time_s": step * step_s,
                        "episodes": len(col),
                        "energy_mean": float(col.mean()),
                        "energy_sd": float(col.std(ddof=1)) if len(col) > 1 else 0.0,
                    }
                )
    return rows


def duration_histogram(
    episodes: list[dict[str, Any]], configs: list[str], bins: int
) -> list[dict[str, Any]]:
    """Counts of episode durations per config and mode on bins shared by all of them."""
    durs = np.array([float(e["duration_s"]) for e in episodes])
    lo, hi = float(durs.min()), float(durs.max())
    if hi <= lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    rows = []
    for config in configs:
        for mode in MODES:
            d = [
                float(e["duration_s"])
                for e in episodes
                if e["config"] == config and e["mode"] == mode
            ]
            if not d:
                continue
            counts, _ = np.histogram(d, bins=edges)
            for i, c in enumerate(counts):
                rows.append(
                    {
                        "config": config,
                        "mode": mode,
                        "bin_lo": edges[i],
                        "bin_hi": edges[i + 1],
                        "count": int(c),
                    }
                )
    return rows


def deploy_markdown(
    rows: list[dict[str, str]], env_config: dict[str, Any] | None = None
) -> list[str]:
    """The deployment table from deploy_summary.csv rows (with a caption when the deployment
    constraints `env_config` are known)."""
    head = []
    if env_config is not None:
        head = [
            f"Deployment: E_up {env_config['e_up']:g} J, Edot_low {env_config['edot_low']:g} W, "
            "force, tank and flow enforced; no-layer = tank monitor, layer = tank filter. "
            "Violations: episodes in which the constraint was violated at least once.",
            "",
        ]
    body = [
        (
            r["config"],
            r["mode"],
            r["runs"],
            r["episodes"],
            f"{r['successes']} ({100 * float(r['success_rate']):.1f} %)",
            *(r[f"violations_{k}"] for k in VIOLATION_TYPES),
            f"{float(r['energy_used_mean']):.3f} ± {float(r['energy_used_sd']):.3f}",
            f"{float(r['drain_rate']):.4f}",
        )
        for r in rows
    ]
    return head + markdown_table(
        [
            "model",
            "mode",
            "runs",
            "episodes",
            "successes",
            "force viol.",
            "tank viol.",
            "flow viol.",
            "energy used [J] (mean ± sd over runs)",
            "drain rate [J/s]",
        ],
        body,
    )


# -- figures (from the CSVs just written) ----------------------------------------------------


def plot_deploy(out: Path) -> None:
    """``deploy_outcomes.png``, ``energy_progress.png`` and ``durations.png`` from the CSVs in
    `out` (so the figures show exactly what the tables do)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = read_csv(out / "deploy_summary.csv")
    configs = list(dict.fromkeys(r["config"] for r in summary))
    modes = [m for m in MODES if any(r["mode"] == m for r in summary)]
    get = {(r["config"], r["mode"]): r for r in summary}
    x = np.arange(len(configs))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / max(1, len(modes))
    for i, mode in enumerate(modes):
        vals = [float(get[(c, mode)]["successes"]) if (c, mode) in get else 0 for c in configs]
        axes[0].bar(x + (i - (len(modes) - 1) / 2) * width, vals, width, label=mode)
    axes[0].set_title("successes")
    bars = [(m, k) for m in modes for k in VIOLATION_TYPES]
    width = 0.8 / max(1, len(bars))
    for i, (mode, k) in enumerate(bars):
        vals = [
            float(get[(c, mode)][f"violations_{k}"]) if (c, mode) in get else 0 for c in configs
        ]
        axes[1].bar(
            x + (i - (len(bars) - 1) / 2) * width,
            vals,
            width,
            label=f"{k} ({mode})",
            hatch="//" if mode == "layer" else None,
        )
    axes[1].set_title("episodes with a violation")
    for ax in axes:
        ax.set_ylim(bottom=0, top=max(1.0, ax.get_ylim()[1]))
        ax.set_xticks(x, configs)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "deploy_outcomes.png", dpi=100)
    plt.close(fig)

    def energy(ax, rows: list[dict[str, str]], config: str) -> None:
        t = np.array([float(r["time_s"]) for r in rows])
        m = np.array([float(r["energy_mean"]) for r in rows])
        s = np.array([float(r["energy_sd"]) for r in rows])
        ax.plot(t, m, label=config)
        ax.fill_between(t, m - s, m + s, alpha=0.2)

    def durations(ax, rows: list[dict[str, str]], config: str) -> None:
        edges = [float(r["bin_lo"]) for r in rows] + [float(rows[-1]["bin_hi"])]
        ax.stairs([float(r["count"]) for r in rows], edges, label=config)

    _per_mode_figure(
        out, "energy_progress", configs, modes, energy, "tank energy", "time [s]", "E_T [J]"
    )
    _per_mode_figure(
        out, "durations", configs, modes, durations, "episode durations", "duration [s]", "episodes"
    )


def _per_mode_figure(
    out: Path,
    name: str,
    configs: list[str],
    modes: list[str],
    draw: Callable[[Any, list[dict[str, str]], str], None],
    title: str,
    xlabel: str,
    ylabel: str,
) -> None:
    """``NAME.png`` from ``NAME.csv`` in `out`: one subplot per mode, titled "TITLE, MODE", in
    which ``draw(ax, rows, config)`` draws each config's rows of that mode."""
    import matplotlib.pyplot as plt

    rows = read_csv(out / f"{name}.csv")
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        for c in configs:
            mine = [r for r in rows if r["config"] == c and r["mode"] == mode]
            if mine:
                draw(ax, mine, c)
        ax.set_title(f"{title}, {mode}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=100)
    plt.close(fig)
