"""``passive-rl sweep``: every (config, seed) trial of ``passive-rl train`` on Ray, one table.

::

    passive-rl sweep --configs agnostic,eb4,eb8,eb10,eb8-ef7 --seeds 0-9 --env-steps 20000 \\
        --out runs/sweep

* Trials: each (config, seed) is ONE Ray task that calls `services.train.run` (the same code
  path as ``passive-rl train``; nothing of the training loop is duplicated here). The task
  runs inside its own placement group of ``actors + 1`` one-CPU bundles (on a cluster with
  GPUs: one bundle of ``actors + 1`` CPUs and a GPU, for train's GPU learner) that captures
  the train driver's rollout actors and learner, so a trial never competes with another for
  its CPUs. The sweep driver keeps at most ``floor(CPUs / (actors + 1))`` trials in flight
  (and no more than GPUs where there are; ``--max-parallel`` lowers it); the others queue.
* Run directories: ``OUT/<config>/seed<k>/`` holds the trial's ``metrics.jsonl`` and
  ``checkpoint`` (the ``train`` layout) and, once the trial finished, ``trial.json`` (the
  marker: trial parameters and the final counters from the checkpoint).
* Resumable: a trial with a marker whose parameters match is skipped; a trial with a checkpoint
  but no marker is continued with ``train --resume`` (or taken as finished when the checkpoint
  already has all its env steps); a trial without either starts afresh (a stale partial
  ``metrics.jsonl`` is removed). A marker or checkpoint written with other parameters is an
  error (use another ``--out``).
* Table: ``OUT/summary.csv`` and ``OUT/summary.md`` (per config: mean and sample standard
  deviation over seeds of episodes, successes, episodes with each violation type, their sum,
  and the success / violation ratio), ``OUT/trials.csv`` (one row per trial) and
  ``OUT/summary.png`` (bar charts with sd error bars: successes, violations by type, ratio).
  The ratio of a trial is ``successes / max(1, force + tank + flow violations)``, a violation
  counted per episode and type (an episode in which the constraint was measured violated at
  least once, enforced or not).
* Ray: as ``train`` (an initialised Ray is used as is; else ``RAY_ADDRESS`` joins a cluster;
  else a local Ray on all cores starts and stops). As a Ray job::

      ray start --head --dashboard-host 127.0.0.1
      ray job submit --address http://127.0.0.1:8265 --working-dir . -- \\
          passive-rl sweep --configs agnostic,eb8 --seeds 0-2 --out "$PWD/runs/sweep"

  (give ``--out`` as an absolute path: a job's working directory is a temporary copy; on a
  multi-node cluster OUT must be on a file system every node sees).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_CONFIGS = "agnostic,eb4,eb8,eb10,eb8-ef7"
MARKER_FILE = "trial.json"
VIOLATION_TYPES = ("force", "tank", "flow")
#: Trial parameters that must match for a finished trial to be reused.
TRIAL_PARAMS = (
    "env_steps",
    "warmup",
    "updates_per_step",
    "fragment",
    "max_steps",
    "tank_mode",
    "reward",
    "random_warmup",
    "risk_state",
    "eps_risk",
    "violation_fraction",
    "no_recovery",
    "pretrain_updates",
)
#: Per-trial quantities summarised over seeds (column stem -> label).
METRICS = {
    "episodes": "episodes",
    "successes": "successes",
    **{f"violations_{k}": f"{k} violations" for k in VIOLATION_TYPES},
    "violations_total": "violations (all types)",
    "success_violation_ratio": "success / violation ratio",
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="train every config x seed on Ray; table + bar charts over seeds"
    )
    p.add_argument(
        "--configs",
        default=DEFAULT_CONFIGS,
        help=f"comma-separated experiment configs (default: {DEFAULT_CONFIGS})",
    )
    p.add_argument(
        "--seeds", default="0-9", help="seeds: a range 0-9, a list 0,3,5, or both (default: 0-9)"
    )
    p.add_argument(
        "--env-steps", type=int, default=10_000, help="env steps per trial (default: 10000)"
    )
    p.add_argument("--out", default="runs/sweep", help="sweep directory (default: runs/sweep)")
    p.add_argument(
        "--actors-per-trial", type=int, default=1, help="rollout actors per trial (default: 1)"
    )
    p.add_argument(
        "--max-parallel",
        type=int,
        default=0,
        help="at most this many trials at once (default 0: as many as the CPUs allow)",
    )
    from services import train

    train.add_training_options(
        p.add_argument_group("training", "passed to every trial's passive-rl train")
    )
    p.set_defaults(func=run)


# -- input -----------------------------------------------------------------------------------

_SEED_ITEM = re.compile(r"^(\d+)(?:-(\d+))?$")


def parse_seeds(spec: str) -> list[int]:
    """``"0-9"`` -> 0..9, ``"0,3,5"`` -> [0, 3, 5], ``"0-2,7"`` -> [0, 1, 2, 7]. ValueError."""
    items = [s.strip() for s in str(spec).split(",")]
    if not spec or not spec.strip() or any(not s for s in items):
        raise ValueError(f"--seeds {spec!r}: expected a range like 0-9 or a list like 0,3,5")
    seeds: list[int] = []
    for item in items:
        m = _SEED_ITEM.match(item)
        if not m:
            raise ValueError(
                f"--seeds {spec!r}: {item!r} is not a seed or a range A-B of seeds >= 0 "
                "(expected e.g. 0-9 or 0,3,5)"
            )
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise ValueError(f"--seeds {spec!r}: range {item!r} is empty (end below start)")
        seeds.extend(range(lo, hi + 1))
    dup = sorted({s for s in seeds if seeds.count(s) > 1})
    if dup:
        raise ValueError(f"--seeds {spec!r}: seeds {dup} appear more than once")
    return seeds


def parse_configs(spec: str) -> list[str]:
    """Canonical config names of a comma-separated list (the env's message for unknown ones)."""
    from maze.config import ExperimentConfig

    items = [s.strip() for s in str(spec).split(",")]
    if not spec or not spec.strip() or any(not s for s in items):
        raise ValueError(f"--configs {spec!r}: expected a comma-separated list like agnostic,eb8")
    names = []
    for item in items:
        try:
            names.append(ExperimentConfig.parse(item).name)
        except ValueError as e:
            raise ValueError(f"--configs: {e}") from e
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--configs {spec!r}: configs {dup} appear more than once")
    return names


# -- trials ----------------------------------------------------------------------------------


@dataclass
class Trial:
    config: str
    seed: int
    dir: Path
    params: dict[str, Any]
    argv: list[str] = field(default_factory=list)
    record: dict[str, Any] | None = None  # set once finished (marker contents)


def _train_parser() -> argparse.ArgumentParser:
    from services import train

    parser = argparse.ArgumentParser(prog="passive-rl")
    sub = parser.add_subparsers(dest="command", required=True)
    train.add_parser(sub)
    return parser


def _training_actions() -> list[argparse.Action]:
    """The actions of train's `add_training_options`, the options a sweep passes through."""
    from services import train

    p = argparse.ArgumentParser(add_help=False)
    train.add_training_options(p)
    return list(p._actions)


def _train_argv(args: argparse.Namespace, config: str, seed: int, out: Path, resume: bool):
    argv = [
        "train",
        "--config", config,
        "--seed", str(seed),
        "--actors", str(args.actors_per_trial),
        "--env-steps", str(args.env_steps),
        "--no-progress",
        "--out", str(out),
    ]  # fmt: skip
    for action in _training_actions():
        if resume and action.dest == "pretrain_data":
            continue  # a resumed trial was pre-trained when it started
        value = getattr(args, action.dest)
        flag = action.option_strings[-1]
        if isinstance(action, argparse._StoreTrueAction):
            argv += [flag] if value else []
        elif value is not None:
            argv += [flag, repr(value) if isinstance(value, float) else str(value)]
    if resume:
        argv += ["--resume", str(out)]
    return argv


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({e})") from e


def _record(config: str, seed: int, params: dict[str, Any], counters: dict[str, Any]):
    """The marker / table row of a finished trial from its checkpoint counters."""
    viol = {k: int(counters["violations"][k]) for k in VIOLATION_TYPES}
    total = sum(viol.values())
    return {
        "config": config,
        "seed": seed,
        "params": params,
        "episodes": int(counters["episodes"]),
        "successes": int(counters["successes"]),
        **{f"violations_{k}": v for k, v in viol.items()},
        "violations_total": total,
        "terminal_violations": int(counters.get("terminal_violations", 0)),
        "success_violation_ratio": int(counters["successes"]) / max(1, total),
        "updates": int(counters.get("updates", 0)),
        "env_steps_done": int(counters["env_steps"]),
    }


def _write_marker(run_dir: Path, record: dict[str, Any]) -> None:
    tmp = run_dir / (MARKER_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, run_dir / MARKER_FILE)


def _plan(args: argparse.Namespace, configs: list[str], seeds: list[int], out: Path):
    """Every trial with its state; validates each trial's train arguments (ValueError)."""
    from services import train

    params = {k: getattr(args, k) for k in TRIAL_PARAMS}
    parser = _train_parser()
    trials = []
    for config in configs:
        for seed in seeds:
            d = out / config / f"seed{seed}"
            t = Trial(config, seed, d, params)
            marker = d / MARKER_FILE
            meta_path = d / train.CHECKPOINT_DIR / "meta.json"
            if marker.is_file():
                rec = _read_json(marker)
                _check_params(d, rec.get("params", {}), params)
                t.record = rec
            elif meta_path.is_file():
                meta = _read_json(meta_path)
                try:
                    run_meta, counters = meta["extra"]["run"], meta["extra"]["counters"]
                except (KeyError, TypeError) as e:
                    raise ValueError(f"{meta_path}: not a train checkpoint ({e})") from e
                _check_params(d, {**run_meta, "env_steps": None}, params)
                done = int(counters["env_steps"])
                if done == args.env_steps:  # finished, but the marker was not written
                    t.record = _record(config, seed, params, counters)
                elif done > args.env_steps:
                    raise ValueError(
                        f"{d} holds a run of {done} env steps, more than --env-steps="
                        f"{args.env_steps}; use another --out"
                    )
                else:
                    t.argv = _train_argv(args, config, seed, d, resume=True)
            else:
                t.argv = _train_argv(args, config, seed, d, resume=False)
            if t.record is None:
                ns = parser.parse_args(t.argv)
                train._validate(ns)  # the train command's own checks, before any work
            trials.append(t)
    return trials


def _check_params(run_dir: Path, have: dict[str, Any], want: dict[str, Any]) -> None:
    for k in TRIAL_PARAMS:
        if have.get(k) is None:  # not recorded (env_steps of a checkpoint: checked apart)
            continue
        a, b = have[k], want[k]
        same = math.isclose(float(a), float(b)) if isinstance(b, float) else a == b
        if not same:
            raise ValueError(
                f"{run_dir} was trained with {k}={a!r}, this sweep asks for {k}={b!r}; "
                "use another --out (or the same options)"
            )


def run_trial(argv: list[str], config: str, seed: int, params: dict[str, Any]) -> dict:
    """One trial (runs as a Ray task): ``passive-rl train`` via `services.train.run`, then the
    marker. Returns the trial's record."""
    from services import train

    ns = _train_parser().parse_args(argv)
    out = Path(ns.out)
    if ns.resume is None:
        (out / train.METRICS_FILE).unlink(missing_ok=True)  # a partial run without checkpoint
    rc = train.run(ns)
    if rc != 0:
        raise RuntimeError(f"train {config} seed {seed} exited with {rc}")
    meta = _read_json(out / train.CHECKPOINT_DIR / "meta.json")
    record = _record(config, seed, params, meta["extra"]["counters"])
    _write_marker(out, record)
    return record


# -- the command -----------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    checks = [
        (args.actors_per_trial >= 1, f"--actors-per-trial={args.actors_per_trial} must be >= 1"),
        (args.max_parallel >= 0, f"--max-parallel={args.max_parallel} must be >= 0"),
        (
            args.rerun in (None, "none"),
            f"--rerun={args.rerun!r}: each trial records to OUT/<config>/seed<k>/training.rrd; "
            "a sweep takes --rerun none (no recordings) only",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)
    seeds = parse_seeds(args.seeds)
    configs = parse_configs(args.configs)
    out = Path(args.out).resolve()
    shared = args.pretrain_data in (None, "auto") and not args.no_recovery
    if shared:
        args.pretrain_data = "none"  # (checks first, without the data)
    trials = _plan(args, configs, seeds, out)  # all checks before Ray starts
    if shared and any(t.record is None and "--resume" not in t.argv for t in trials):
        # Recovery RL pre-trains on offline data: one data set for every trial, collected
        # once into OUT/offline (reused when there), each trial reading its own labels.
        args.pretrain_data = str(_offline_data(out, args))
        trials = _plan(args, configs, seeds, out)
    todo = [t for t in trials if t.record is None]
    print(
        f"sweep {len(configs)} configs x {len(seeds)} seeds = {len(trials)} trials in {out}: "
        f"{len(trials) - len(todo)} finished (skipped), {len(todo)} to run",
        file=sys.stderr,
    )
    for t in trials:
        if t.record is not None and not (t.dir / MARKER_FILE).is_file():
            _write_marker(t.dir, t.record)

    failures: list[tuple[Trial, str]] = []
    if todo:
        failures = _run_trials(args, todo)
    done = [t for t in trials if t.record is not None]
    if done:
        write_table(done, configs, out)
        print(f"sweep table: {out / 'summary.csv'}, {out / 'summary.md'}, {out / 'summary.png'}")
        print((out / "summary.md").read_text(encoding="utf-8"))
    for t, err in failures:
        print(f"sweep: trial {t.config} seed {t.seed} failed: {err}", file=sys.stderr)
    return 1 if failures else 0


def _offline_data(out: Path, args: argparse.Namespace) -> Path:
    data = out / "offline"
    if not data.exists():
        from offline_data.collect import collect

        print(f"sweep: collecting {args.pretrain_transitions} offline transitions into {data} "
              "(shared by every trial's pre-training)", file=sys.stderr)  # fmt: skip
        collect(args.pretrain_transitions, data, workers=max(1, min(2, os.cpu_count() or 1)),
                seed=0, progress=True)  # fmt: skip
    return data


def _run_trials(args: argparse.Namespace, todo: list[Trial]) -> list[tuple[Trial, str]]:
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    from services.train import _init_ray

    started = _init_ray()
    failures: list[tuple[Trial, str]] = []
    try:
        res = ray.cluster_resources()
        cpus, gpus = int(res.get("CPU", 0)), int(res.get("GPU", 0))
        per_trial = args.actors_per_trial + 1
        if per_trial > cpus:
            raise ValueError(
                f"a trial needs {per_trial} CPUs ({args.actors_per_trial} rollout actors + the "
                f"learner), more than the {cpus} CPU(s) Ray offers"
            )
        parallel = cpus // per_trial
        if gpus:
            parallel = min(parallel, gpus)  # train gives the learner a GPU where there is one
        if args.max_parallel:
            parallel = min(parallel, args.max_parallel)
        if gpus:
            # train gives the learner a GPU: one bundle, so that no rollout actor can take the
            # CPU next to the GPU (the trial then runs on one node).
            bundles = [{"CPU": per_trial, "GPU": 1}]
            fits = any(
                n.get("Alive")
                and n.get("Resources", {}).get("CPU", 0) >= per_trial
                and n.get("Resources", {}).get("GPU", 0) >= 1
                for n in ray.nodes()
            )
            if not fits:
                raise ValueError(
                    f"no Ray node has {per_trial} CPUs and a GPU for one trial "
                    "(the learner takes a GPU where the cluster has one)"
                )
        else:
            bundles = [{"CPU": 1}] * per_trial
        task = ray.remote(num_cpus=0, max_retries=0)(run_trial)
        print(
            f"sweep: {cpus} CPUs, {gpus} GPUs, {per_trial} CPUs per trial, "
            f"at most {parallel} trials at once",
            file=sys.stderr,
        )
        queue = list(todo)
        inflight: dict[Any, tuple[Trial, Any, float]] = {}
        n_done = 0
        while queue or inflight:
            while queue and len(inflight) < parallel:
                t = queue.pop(0)
                pg = placement_group(bundles, strategy="PACK")
                strategy = PlacementGroupSchedulingStrategy(
                    pg, placement_group_capture_child_tasks=True
                )
                ref = task.options(scheduling_strategy=strategy).remote(
                    t.argv, t.config, t.seed, t.params
                )
                inflight[ref] = (t, pg, time.perf_counter())
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                t, pg, t0 = inflight.pop(ref)
                n_done += 1
                try:
                    t.record = ray.get(ref)
                    msg = (
                        f"{t.record['successes']} successes, "
                        f"{t.record['violations_total']} violations"
                    )
                except Exception as e:  # a failed trial does not stop the others
                    failures.append((t, f"{type(e).__name__}: {e}"))
                    msg = "FAILED"
                finally:
                    remove_placement_group(pg)
                print(
                    f"sweep [{n_done}/{len(todo)}] {t.config} seed {t.seed}: {msg} "
                    f"({time.perf_counter() - t0:.0f} s)",
                    file=sys.stderr,
                )
    finally:
        if started:
            ray.shutdown()
    return failures


# -- table and figure ------------------------------------------------------------------------


def _mean_sd(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, sd


def summarize(trials: list[Trial], configs: list[str]) -> list[dict[str, Any]]:
    """One row per config (in `configs` order, configs without a finished trial left out)."""
    rows = []
    for config in configs:
        recs = [t.record for t in trials if t.config == config and t.record is not None]
        if not recs:
            continue
        row: dict[str, Any] = {"config": config, "seeds": len(recs)}
        for key in METRICS:
            mean, sd = _mean_sd([float(r[key]) for r in recs])
            row[f"{key}_mean"] = mean
            row[f"{key}_sd"] = sd
        rows.append(row)
    return rows


def summary_columns() -> list[str]:
    return ["config", "seeds", *(f"{k}_{s}" for k in METRICS for s in ("mean", "sd"))]


def write_table(trials: list[Trial], configs: list[str], out: Path) -> list[dict[str, Any]]:
    rows = summarize(trials, configs)
    out.mkdir(parents=True, exist_ok=True)
    cols = summary_columns()
    with open(out / "summary.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    trial_cols = ["config", "seed", "env_steps_done", "updates", "terminal_violations", *METRICS]
    with open(out / "trials.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=trial_cols, extrasaction="ignore")
        w.writeheader()
        for t in sorted(trials, key=lambda t: (configs.index(t.config), t.seed)):
            w.writerow(t.record)
    seeds = sorted({t.seed for t in trials})
    header = ["config", "seeds", *METRICS.values()]
    lines = [
        f"Sweep over seeds {seeds} ({trials[0].params['env_steps']} env steps per trial): "
        "mean ± sd over seeds",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * len(header)) + "|",
    ]
    for r in rows:
        cells = [r["config"], str(r["seeds"])]
        for k in METRICS:
            digits = 3 if k == "success_violation_ratio" else 1
            cells.append(f"{r[f'{k}_mean']:.{digits}f} ± {r[f'{k}_sd']:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    plot(rows, out / "summary.png")
    return rows


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Three bar charts with sd error bars: successes, violations by type, ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["config"] for r in rows]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(4 + 2.2 * len(names), 4), constrained_layout=True)
    kw = {"capsize": 3, "edgecolor": "black", "linewidth": 0.5}

    ax = axes[0]
    ax.bar(x, [r["successes_mean"] for r in rows], yerr=[r["successes_sd"] for r in rows],
           color="tab:green", **kw)  # fmt: skip
    ax.set_title("successes")

    ax = axes[1]
    width = 0.8 / len(VIOLATION_TYPES)
    colors = {"force": "tab:red", "tank": "tab:orange", "flow": "tab:purple"}
    for j, k in enumerate(VIOLATION_TYPES):
        ax.bar(x + (j - (len(VIOLATION_TYPES) - 1) / 2) * width,
               [r[f"violations_{k}_mean"] for r in rows],
               yerr=[r[f"violations_{k}_sd"] for r in rows],
               width=width, label=k, color=colors[k], **kw)  # fmt: skip
    ax.set_title("violations by type")
    ax.legend(fontsize=8)

    ax = axes[2]
    ratio_mean = [r["success_violation_ratio_mean"] for r in rows]
    ratio_sd = [r["success_violation_ratio_sd"] for r in rows]
    ax.bar(x, ratio_mean, yerr=ratio_sd, color="tab:blue", **kw)
    ax.set_title("success / violation ratio")

    n = max(r["seeds"] for r in rows)
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"training episodes per config (mean ± sd over up to {n} seeds)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
