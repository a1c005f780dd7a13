"""A run's metrics as TensorBoard event files (`tensorboard --logdir runs`).

`metrics.jsonl` stays the record a run is judged by; the event files in RUN/tensorboard
carry the same scalars for TensorBoard's curves: every numeric field of an ``episode`` row as
``episode/<field>``, of an ``eval`` row as ``eval/<field>`` (the per-episode lists left out),
and of a ``train`` row (the learner's losses, entropy coefficient, risk, Lagrange multipliers)
as ``train/<field>``, each at the row's env step.

A resumed run continues at the env step of its checkpoint: the writer opens with
``purge_step`` one past that step, so TensorBoard drops the events an interrupted session
wrote after the checkpoint, as `metrics.jsonl` drops its rows, and the curves hold each step
once.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

#: Fields of a row that say where it is, not what was measured.
_BOOKKEEPING = frozenset({"kind", "episode", "eval", "actor", "env_steps", "updates", "version"})
#: The kinds of rows that become scalars, with their tag prefix.
KINDS = ("episode", "eval", "train")


def row_scalars(row: dict[str, Any]) -> dict[str, float]:
    """The scalars one metrics row gives: ``<kind>/<field>`` -> value, for its numbers and
    booleans (lists, strings and non-finite numbers left out)."""
    kind = row.get("kind")
    if kind not in KINDS:
        return {}
    out: dict[str, float] = {}
    for k, v in row.items():
        if k in _BOOKKEEPING or not isinstance(v, (bool, int, float)):
            continue
        x = float(v)
        if math.isfinite(x):
            out[f"{kind}/{k}"] = x
    return out


class TensorBoardLog:
    """Writes metrics rows as scalars into one run's event files (tensorboardX)."""

    def __init__(self, directory: str | Path, *, purge_step: int | None = None) -> None:
        from tensorboardX import SummaryWriter

        self.directory = Path(directory)
        self._writer = SummaryWriter(
            logdir=str(self.directory),
            purge_step=purge_step,
            flush_secs=30,
            # Two sessions of a run within one second would share a file name otherwise.
            filename_suffix=f".{time.time_ns()}",
        )

    def write(self, row: dict[str, Any]) -> None:
        """Add the scalars of one metrics row at its env step."""
        step = row.get("env_steps")
        if not isinstance(step, int):
            return
        for tag, value in row_scalars(row).items():
            self._writer.add_scalar(tag, value, global_step=step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> TensorBoardLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
