"""The files of an evaluation: CSV tables written and read back the same on every platform,
``run_info.json`` (the command line that reproduces it, the runs, the library versions), and
the reports' inputs (one directory or several, `input_dirs`)."""

from __future__ import annotations

import csv
import json
import platform
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from training.eval_episodes import EPISODE_SEED_BASE
from training.eval_runs import Run

#: The file every evaluation writes next to its CSVs (command line, versions), which the report
#: quotes.
RUN_INFO = "run_info.json"

#: One input directory of a report, several (a sequence, or one string of comma-separated
#: paths: the breadth's one directory per config), or none.
Dirs = str | Path | Sequence[str | Path] | None


def input_dirs(spec: Dirs) -> list[Path]:
    """The directories of a report's input, in their order."""
    if spec is None:
        return []
    if isinstance(spec, Path):
        return [spec]
    if isinstance(spec, str):
        return [Path(x.strip()) for x in spec.split(",") if x.strip()]
    return [Path(x) for x in spec]


def read_run_info(directory: Path) -> dict[str, Any] | None:
    """A directory's ``run_info.json`` (None where it has none, or an unreadable one)."""
    path = directory / RUN_INFO
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except ValueError:
        return None
    return info if isinstance(info, dict) else None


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
