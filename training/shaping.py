"""The 2 x 2 that separates the training constraint from the reward shaping (claim 3's
follow-up): agnostic and an aware config, each trained with and without the energy cost in the
reward, deployed behind the layer in the efficiency experiment's settings.

An aware config (e.g. eb8) differs from agnostic in two ways at once: its budget is enforced in
training, and its reward pays an energy cost (``ENERGY_COST_PER_BUDGET / budget`` per joule;
agnostic's is 0). The four cells (agnostic and the aware config, each at energy cost 0 and at
the aware config's cost) come from `training.efficiency` runs, one per training (its
``efficiency_runs.csv``, whose ``energy_cost`` column says what each run's reward paid; an
older table without it is read as the config's default). Per setting and figure (commanded
power, energy per metre, time to exit), with the seed as the unit:

* each cell's interquartile mean with its bootstrap interval;
* the constraint's effect, aware minus agnostic averaged over both costs;
* the shaping's effect, with the cost minus without averaged over both configs;
* their interaction (the constraint's effect with the cost minus without);

each a contrast of the cells' means with a stratified bootstrap interval
(`training.intervals.contrast_interval`): an effect "lowers" or "raises" the figure where its
interval excludes 0, else it is inconclusive.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from training.eval_files import read_csv
from training.intervals import Interval, contrast_interval, iqm_interval
from training.stats import markdown_table

BASELINE = "agnostic"
#: The figures of the 2 x 2: (efficiency_runs.csv column, words, unit).
FIGURES = (
    ("commanded_power_w", "commanded power", "W"),
    ("energy_per_m", "energy per metre", "J/m"),
    ("time_to_exit_s", "time to exit", "s"),
)
#: The effects: name and the weights of the cells (agnostic, 0), (agnostic, c), (aware, 0),
#: (aware, c).
EFFECTS = (
    ("constraint (aware - agnostic)", (-0.5, -0.5, 0.5, 0.5)),
    ("shaping (energy cost - none)", (-0.5, 0.5, -0.5, 0.5)),
    ("interaction", (1.0, -1.0, -1.0, 1.0)),
)


def _default_cost(config: str) -> float:
    from training.config import TrainConfig

    return TrainConfig(config=config).effective_energy_cost


def read_cells(dirs: Sequence[Path]) -> list[dict[str, Any]]:
    """The per-seed rows of the efficiency runs in `dirs`, each with its ``energy_cost`` as a
    number (an older table's rows: their config's default)."""
    rows: list[dict[str, Any]] = []
    for d in dirs:
        path = d / "efficiency_runs.csv"
        if not path.is_file():
            continue
        for r in read_csv(path):
            cost = r.get("energy_cost", "")
            rows.append({**r, "energy_cost": float(cost) if cost else _default_cost(r["config"])})
    return rows


def _settings(rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    return list(dict.fromkeys((r["budget"], r["flow"]) for r in rows))


def design(rows: list[dict[str, Any]]) -> tuple[str, float] | None:
    """The aware config and its energy cost where the rows hold all four cells, else None."""
    aware = [c for c in dict.fromkeys(r["config"] for r in rows) if c != BASELINE]
    for config in aware:
        cost = _default_cost(config)
        if cost <= 0:
            continue
        have = {(r["config"], r["energy_cost"]) for r in rows}
        if all((c, k) in have for c in (BASELINE, config) for k in (0.0, cost)):
            return config, cost
    return None


def _values(rows: list[dict[str, Any]], config: str, cost: float, setting: tuple, col: str):
    out = []
    for r in rows:
        if (
            r["config"] == config
            and r["energy_cost"] == cost
            and (r["budget"], r["flow"]) == setting
        ):
            v = float(r[col])
            if math.isfinite(v):
                out.append(v)
    return out


def _effect_words(ci: Interval) -> str:
    if math.isnan(ci.low):
        return "inconclusive"
    if ci.high < 0:
        return "lowers"
    if ci.low > 0:
        return "raises"
    return "inconclusive"


def effects(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per setting, figure and effect: the contrast with its interval and words (empty where
    the rows lack a cell)."""
    found = design(rows)
    if found is None:
        return []
    aware, cost = found
    cells = ((BASELINE, 0.0), (BASELINE, cost), (aware, 0.0), (aware, cost))
    out = []
    for setting in _settings(rows):
        for col, _, _ in FIGURES:
            groups = [_values(rows, c, k, setting, col) for c, k in cells]
            if any(not g for g in groups):
                continue
            for name, weights in EFFECTS:
                ci = contrast_interval(groups, weights)
                out.append(
                    {"budget": setting[0], "flow": setting[1], "figure": col, "effect": name,
                     "interval": ci, "words": _effect_words(ci)}
                )  # fmt: skip
    return out


def _cell(values: list[float]) -> str:
    return str(iqm_interval([values])) if values else "-"


def shaping_markdown(dirs: Sequence[Path]) -> list[str]:
    """The report's section: the cells, then the effects (a line saying what is missing where
    the efficiency runs do not hold the four cells)."""
    rows = read_cells(dirs)
    found = design(rows)
    if found is None:
        have = sorted({(r["config"], r["energy_cost"]) for r in rows})
        return [
            "The 2 x 2 needs agnostic and an aware config each trained with and without the "
            f"energy cost; the efficiency runs given hold {have or 'none'}."
        ]
    aware, cost = found
    cells = ((BASELINE, 0.0), (BASELINE, cost), (aware, 0.0), (aware, cost))
    lines = [
        f"Cells: {BASELINE} and {aware}, each trained with energy cost 0 and {cost:g} per J "
        "(the reward's shaping), deployed behind the layer; IQM over seeds [95 % bootstrap].",
        "",
    ]
    body = []
    for setting in _settings(rows):
        for col, words, unit in FIGURES:
            vals = [_values(rows, c, k, setting, col) for c, k in cells]
            body.append([setting[0], setting[1], f"{words} [{unit}]", *map(_cell, vals)])
    header = ["E_up [J]", "flow limit [W]", "figure",
              *(f"{c}, energy cost {k:g}" for c, k in cells)]  # fmt: skip
    lines += [*markdown_table(header, body), ""]
    label = {col: f"{words} [{unit}]" for col, words, unit in FIGURES}
    eff = [[e["budget"], e["flow"], label[e["figure"]], e["effect"], str(e["interval"]),
            e["words"]] for e in effects(rows)]  # fmt: skip
    lines += markdown_table(
        ["E_up [J]", "flow limit [W]", "figure", "effect", "difference [95 %]", "reading"], eff
    )
    return lines
