"""``passive-rl evaluate``: the paper's model tests and deployment experiments on saved runs.

::

    passive-rl evaluate model-test --runs runs/sweep --episodes 100 --seeds 3 --out runs/model-test
    passive-rl evaluate deploy --runs runs/sweep --episodes 100 --budget 6 --flow -0.5 \\
        --out runs/deploy
    passive-rl evaluate report --sweep runs/sweep --model-test runs/model-test \\
        --deploy runs/deploy --out docs/results/README.md

* Runs: every directory under ``--runs`` with a ``checkpoint/meta.json`` (the ``train`` /
  ``sweep`` layout). Its config and seed are the checkpoint's ``extra.run.env_config`` /
  ``extra.run.seed`` (what ``train`` stores), else parsed from the path (``<config>/seed<k>``
  as ``sweep`` writes, or ``<config>-s<k>`` as ``train`` does by default).
* Episodes: deterministic Recovery RL action selection (`actors.evaluation.EvaluationActor`),
  env reset seeds ``EPISODE_SEED_BASE + i`` for episode i, the same for every model and mode.
  Episodes run in parallel on Ray actors (an initialised Ray is used as is; else
  ``RAY_ADDRESS`` joins a cluster; else a local Ray on all cores starts and stops);
  ``--local`` runs them in this process instead.
* ``model-test``: up to ``--seeds`` runs per config (lowest seeds first), each under its own
  training constraint settings (its config, tank monitor mode). ``OUT/model_test.csv`` /
  ``.md`` (per config, as the paper's Table 3: episodes with a force / tank / flow violation,
  summed over seeds, ``-`` where the config does not enforce that constraint; successes mean
  ± sample sd over seeds), ``OUT/model_test_runs.csv`` (per run), ``OUT/episodes.csv``.
* ``deploy``: every selected run without the passivity layer (tank ``monitor``) and with it
  (tank ``filter``), both under the deployment constraints ``{e_up: --budget, edot_low:
  --flow, enforce: force, tank, flow}``. Files: ``deploy_summary.csv`` / ``.md`` and
  ``deploy_runs.csv`` (successes, violations, energy, drain rate per config / run and mode),
  ``deploy_outcomes.png`` (grouped bars), ``energy_progress.csv`` / ``.png`` (tank energy over
  time: mean and ± sd band over all episodes of a config that are still running at that time),
  ``durations.csv`` / ``.png`` (histogram of episode durations), ``episodes.csv``.
* Every command also writes ``OUT/run_info.json`` (its command line and library versions),
  which the report quotes.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import re
import shlex
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

VIOLATION_TYPES = ("force", "tank", "flow")
#: Env reset seed of test episode 0 (far from the training streams' seeds).
EPISODE_SEED_BASE = 1_000_000
#: Episodes per actor request (small enough to spread a few models over many actors).
CHUNK = 10
#: Deployment modes: name -> tank mode.
MODES = {"no-layer": "monitor", "layer": "filter"}
RUN_INFO = "run_info.json"
EPISODE_COLUMNS = (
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
MODEL_TEST_COLUMNS = (
    "config",
    "seeds",
    "seed_list",
    "episodes_per_seed",
    *(f"{k}_violations" for k in VIOLATION_TYPES),
    *(f"{k}_measured" for k in VIOLATION_TYPES),
    "successes_mean",
    "successes_sd",
)
RUN_COLUMNS = (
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


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="model tests, deployment experiments and the report")
    cmds = p.add_subparsers(dest="evaluate_command", required=True, metavar="SUBCOMMAND")

    def common(c: argparse.ArgumentParser, out_default: str) -> None:
        c.add_argument("--runs", required=True, help="directory holding run dirs (e.g. a sweep)")
        c.add_argument("--episodes", type=int, default=100, help="episodes per model (default 100)")
        c.add_argument(
            "--seeds", type=int, default=3, help="at most this many runs per config (default 3)"
        )
        c.add_argument(
            "--out", default=None, help=f"output directory (default: RUNS/{out_default})"
        )
        c.add_argument(
            "--max-steps", type=int, default=200, help="episode time limit in env steps (200)"
        )
        c.add_argument(
            "--configs", default=None, help="comma-separated configs to evaluate (default: all)"
        )
        c.add_argument(
            "--workers", type=int, default=0, help="Ray actors (default 0: one per CPU Ray offers)"
        )
        c.add_argument("--local", action="store_true", help="run in this process, without Ray")

    mt = cmds.add_parser("model-test", help="each model under its own training constraints")
    common(mt, "model-test")
    mt.set_defaults(func=run_model_test)

    dp = cmds.add_parser("deploy", help="each model without and with the passivity layer")
    common(dp, "deploy")
    dp.add_argument("--budget", type=float, default=6.0, help="tank E_up [J] (default 6)")
    dp.add_argument("--flow", type=float, default=-0.5, help="Edot_low [W] (default -0.5)")
    dp.add_argument("--bins", type=int, default=20, help="duration histogram bins (default 20)")
    dp.set_defaults(func=run_deploy)

    rp = cmds.add_parser("report", help="Markdown report from the evaluation CSVs")
    rp.add_argument("--out", required=True, help="report file (e.g. docs/results/README.md)")
    rp.add_argument("--sweep", default=None, help="sweep directory (summary.csv)")
    rp.add_argument("--model-test", default=None, help="model-test output directory")
    rp.add_argument("--deploy", default=None, help="deploy output directory")
    rp.add_argument("--commands", default=None, help="file listing the commands run (optional)")
    rp.set_defaults(func=run_report)


# -- runs ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    config: str
    seed: int
    dir: Path

    @property
    def checkpoint(self) -> Path:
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
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            run_meta = meta.get("extra", {}).get("run", {}) or {}
        except (OSError, ValueError, AttributeError):
            run_meta = {}
        p_config, p_seed = _from_path(run_dir)
        config = run_meta.get("env_config", p_config)
        seed = run_meta.get("seed", p_seed)
        if config is None:
            print(f"evaluate: {run_dir}: config unknown, skipped", file=sys.stderr)
            continue
        runs.append(Run(str(config), int(seed if seed is not None else 0), run_dir))
    if not runs:
        raise ValueError(f"--runs {root}: no run directories with a checkpoint/meta.json")
    return sorted(runs, key=lambda r: (r.config, r.seed, str(r.dir)))


def select_runs(runs: list[Run], per_config: int, configs: str | None = None) -> list[Run]:
    """Up to `per_config` runs per config (lowest seeds first), configs in `configs` order."""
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
    return [r for c in names for r in by_config[c][:per_config]]


def config_order(names: Iterable[str]) -> list[str]:
    """agnostic first, then by budget, flow limit (the paper's order)."""
    from maze.config import ExperimentConfig

    def key(name: str) -> tuple:
        try:
            cfg = ExperimentConfig.parse(name)
        except ValueError:
            return (2, 0.0, 0.0, name)
        if name == "agnostic":
            return (0, 0.0, 0.0, name)
        flow = -cfg.tank.edot_low if "flow" in cfg.enforce else math.inf
        return (1, cfg.tank.e_up, -flow, name)

    return sorted(set(names), key=key)


# -- running episodes ------------------------------------------------------------------------


def _validate(args: argparse.Namespace) -> None:
    checks = [
        (args.episodes >= 1, f"--episodes={args.episodes} must be >= 1"),
        (args.seeds >= 1, f"--seeds={args.seeds} must be >= 1"),
        (args.max_steps >= 1, f"--max-steps={args.max_steps} must be >= 1"),
        (args.workers >= 0, f"--workers={args.workers} must be >= 0"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)


def run_jobs(jobs: list[dict[str, Any]], workers: int, local: bool) -> list[list[dict]]:
    """Each job: checkpoint, config, tank_mode, seeds, max_steps. Returns their records, in order.

    Jobs are split into requests of at most CHUNK episodes, spread over Ray actors (each with at
    most one request outstanding) or run here with `local`."""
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
    from services.train import _init_ray

    started = _init_ray()
    actors: list[Any] = []
    try:
        cpus = max(1, int(ray.available_resources().get("CPU", ray.cluster_resources()["CPU"])))
        n = min(workers or cpus, len(requests))
        Actor = remote_evaluation_actor()
        actors = [Actor.remote() for _ in range(n)]
        pool = ActorPool(actors)
        outs = pool.map(lambda a, r: a.evaluate.remote(**r[1]), requests)
        for (j, _), recs in zip(requests, outs, strict=True):
            results[j].extend(recs)
        return results
    finally:
        if started:
            ray.shutdown()
        else:
            for a in actors:
                ray.kill(a)


def _episode_seeds(n: int) -> list[int]:
    return [EPISODE_SEED_BASE + i for i in range(n)]


# -- output helpers --------------------------------------------------------------------------


def _fmt(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return v


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict[str, Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in columns})


def read_csv(path: str | Path) -> list[dict[str, str]]:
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


def write_run_info(out: Path, args: argparse.Namespace, runs: list[Run], t0: float) -> None:
    skip = {"func"}
    info = {
        "command": _reconstruct(args),
        "arguments": {k: v for k, v in vars(args).items() if k not in skip},
        "runs": [{"config": r.config, "seed": r.seed, "dir": str(r.dir)} for r in runs],
        "episode_seeds": f"{EPISODE_SEED_BASE} + i",
        "versions": versions(),
        "wall_s": round(time.perf_counter() - t0, 3),
        "finished_unix": time.time(),
    }
    (out / RUN_INFO).write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")


def _reconstruct(args: argparse.Namespace) -> str:
    """The command line that reproduces this evaluation (every option spelled out)."""
    parts = ["passive-rl", "evaluate", args.evaluate_command]
    for k, v in vars(args).items():
        if k in ("func", "command", "evaluate_command") or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        parts += [flag] if v is True else [flag, str(v)]
    return " ".join(shlex.quote(p) for p in parts)


def _mean_sd(values: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def _episode_rows(run: Run, mode: str, tank_mode: str, records: list[dict]) -> list[dict]:
    return [
        {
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


def _run_row(run: Run, mode: str, records: list[dict]) -> dict[str, Any]:
    dur = sum(r["duration_s"] for r in records)
    energy = sum(r["energy_used"] for r in records)
    return {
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


def _out_dir(args: argparse.Namespace, default: str) -> Path:
    out = Path(args.out) if args.out else Path(args.runs) / default
    out.mkdir(parents=True, exist_ok=True)
    return out


def _md_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


# -- model test ------------------------------------------------------------------------------


def run_model_test(args: argparse.Namespace) -> int:
    from maze.config import ExperimentConfig

    _validate(args)
    t0 = time.perf_counter()
    runs = select_runs(find_runs(args.runs), args.seeds, args.configs)
    for r in runs:
        ExperimentConfig.parse(r.config)  # an unknown name fails before any work
    out = _out_dir(args, "model-test")
    seeds = _episode_seeds(args.episodes)
    jobs = [
        {
            "checkpoint": str(r.checkpoint.resolve()),
            "config": r.config,
            "tank_mode": "monitor",
            "seeds": seeds,
            "max_steps": args.max_steps,
        }
        for r in runs
    ]
    print(
        f"evaluate model-test: {len(runs)} runs x {args.episodes} episodes -> {out}",
        file=sys.stderr,
    )
    results = run_jobs(jobs, args.workers, args.local)

    episodes = []
    run_rows = []
    for run, recs in zip(runs, results, strict=True):
        episodes += _episode_rows(run, "model-test", "monitor", recs)
        run_rows.append(_run_row(run, "model-test", recs))
    rows = model_test_table(run_rows, args.episodes)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episodes)
    write_csv(out / "model_test_runs.csv", RUN_COLUMNS, run_rows)
    write_csv(out / "model_test.csv", MODEL_TEST_COLUMNS, rows)
    md = model_test_markdown(read_csv(out / "model_test.csv"))
    (out / "model_test.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    write_run_info(out, args, runs, t0)
    print("\n".join(md))
    return 0


def model_test_table(run_rows: list[dict[str, Any]], episodes: int) -> list[dict[str, Any]]:
    from maze.config import ExperimentConfig

    rows = []
    for config in config_order(r["config"] for r in run_rows):
        mine = [r for r in run_rows if r["config"] == config]
        enforced = ExperimentConfig.parse(config).enforce
        mean, sd = _mean_sd([r["successes"] for r in mine])
        row: dict[str, Any] = {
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
    body = [
        (
            r["config"],
            r["seeds"],
            *(r[f"{k}_violations"] for k in VIOLATION_TYPES),
            f"{float(r['successes_mean']):.1f} ± {float(r['successes_sd']):.1f}",
        )
        for r in rows
    ]
    return head + _md_table(
        ["run", "seeds", "force viol.", "tank viol.", "flow viol.", "successes (mean ± sd)"], body
    )


# -- deployment ------------------------------------------------------------------------------


def run_deploy(args: argparse.Namespace) -> int:
    _validate(args)
    if not (math.isfinite(args.budget) and args.budget > 0):
        raise ValueError(f"--budget={args.budget} must be a finite number > 0")
    if not (math.isfinite(args.flow) and args.flow < 0):
        raise ValueError(f"--flow={args.flow} must be a finite number < 0 (a power limit)")
    if args.bins < 1:
        raise ValueError(f"--bins={args.bins} must be >= 1")
    t0 = time.perf_counter()
    runs = select_runs(find_runs(args.runs), args.seeds, args.configs)
    out = _out_dir(args, "deploy")
    env_config = {
        "name": f"deploy-eb{args.budget:g}-edot{args.flow:g}",
        "e_up": args.budget,
        "edot_low": args.flow,
        "enforce": list(VIOLATION_TYPES),
    }
    seeds = _episode_seeds(args.episodes)
    keys = [(r, mode) for r in runs for mode in MODES]
    jobs = [
        {
            "checkpoint": str(r.checkpoint.resolve()),
            "config": env_config,
            "tank_mode": MODES[mode],
            "seeds": seeds,
            "max_steps": args.max_steps,
        }
        for r, mode in keys
    ]
    print(
        f"evaluate deploy: {len(runs)} runs x {len(MODES)} modes x {args.episodes} episodes "
        f"(E_up {args.budget} J, Edot_low {args.flow} W) -> {out}",
        file=sys.stderr,
    )
    results = run_jobs(jobs, args.workers, args.local)

    episodes, run_rows, traces = [], [], []
    for (run, mode), recs in zip(keys, results, strict=True):
        episodes += _episode_rows(run, mode, MODES[mode], recs)
        run_rows.append(_run_row(run, mode, recs))
        traces += [(run.config, mode, r["tank_energy"]) for r in recs]
    configs = config_order(r.config for r in runs)
    summary = deploy_summary(run_rows, configs)
    write_csv(out / "episodes.csv", EPISODE_COLUMNS, episodes)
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
        duration_histogram(episodes, configs, args.bins),
    )
    md = deploy_markdown(read_csv(out / "deploy_summary.csv"), env_config)
    (out / "deploy_summary.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    plot_deploy(out)
    write_run_info(out, args, runs, t0)
    print("\n".join(md))
    return 0


def _tick_dt() -> float:
    from maze.scene import build_scene

    return float(build_scene().model.opt.timestep)


def deploy_summary(run_rows: list[dict[str, Any]], configs: list[str]) -> list[dict[str, Any]]:
    rows = []
    for config in configs:
        for mode in MODES:
            mine = [r for r in run_rows if r["config"] == config and r["mode"] == mode]
            if not mine:
                continue
            eps = sum(r["episodes"] for r in mine)
            succ = [r["successes"] for r in mine]
            mean, sd = _mean_sd(succ)
            e_mean, e_sd = _mean_sd([r["mean_energy_used"] for r in mine])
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
    return head + _md_table(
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

    prog = read_csv(out / "energy_progress.csv")
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        for c in configs:
            rows = [r for r in prog if r["config"] == c and r["mode"] == mode]
            if not rows:
                continue
            t = np.array([float(r["time_s"]) for r in rows])
            m = np.array([float(r["energy_mean"]) for r in rows])
            s = np.array([float(r["energy_sd"]) for r in rows])
            ax.plot(t, m, label=c)
            ax.fill_between(t, m - s, m + s, alpha=0.2)
        ax.set_title(f"tank energy, {mode}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("E_T [J]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "energy_progress.png", dpi=100)
    plt.close(fig)

    hist = read_csv(out / "durations.csv")
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        for c in configs:
            rows = [r for r in hist if r["config"] == c and r["mode"] == mode]
            if not rows:
                continue
            edges = [float(r["bin_lo"]) for r in rows] + [float(rows[-1]["bin_hi"])]
            counts = [float(r["count"]) for r in rows]
            ax.stairs(counts, edges, label=c)
        ax.set_title(f"episode durations, {mode}")
        ax.set_xlabel("duration [s]")
        ax.set_ylabel("episodes")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "durations.png", dpi=100)
    plt.close(fig)


# -- report ----------------------------------------------------------------------------------


def run_report(args: argparse.Namespace) -> int:
    from services.report import build_report

    path = build_report(
        args.out,
        sweep_dir=args.sweep,
        model_test_dir=args.model_test,
        deploy_dir=args.deploy,
        commands_file=args.commands,
    )
    print(f"report: {path}")
    return 0
