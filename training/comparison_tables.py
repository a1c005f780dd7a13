"""The comparison learners of a report (plain SAC, SAC-Lagrangian) beside the sweep's own,
seed by seed: rates per seed with bootstrap intervals and a verdict per measure."""

from __future__ import annotations

from maze.config import config_order
from training.config import learner_name
from training.paper import seed_rates
from training.stats import markdown_table
from training.training_claims import one_learner

#: The key under which a report's tagged tables keep each row's source directory.
SOURCE_KEY = "_source"


def arm_name(row: dict[str, str], several: bool) -> str:
    """A comparison row's learner, with its grid point where it has one, and its sweep's
    directory where there are several."""
    name = learner_name(row)
    name = f"{name} {row['variant']}" if row.get("variant") else name
    return f"{name} ({row[SOURCE_KEY]})" if several and row.get(SOURCE_KEY) else name


#: The per-seed measures `comparison_intervals_markdown` compares: label, numerator column of
#: trials.csv (over the seed's episodes), and whether higher is better.
_COMPARED = (
    ("training success rate", "successes", True),
    ("episodes ended by a violation, per episode", "terminal_violations", False),
)


def comparison_intervals_markdown(
    trials: list[dict[str, str]] | None, comparison: list[dict[str, str]] | None
) -> list[str]:
    """Per config, the sweep's learner (Recovery RL) seed by seed against each comparison
    learner's seeds (trials.csv): the training success rate and the share of episodes a
    violation ended, each as the IQM over seeds with its bootstrap interval, and the
    probability that a seed of the sweep's learner does better, with its verdict. [] without
    both tables."""
    from training.intervals import iqm_interval, probability_of_improvement, verdict

    if not trials or not comparison:
        return []
    ours, _ = one_learner(trials)
    several = len({r.get(SOURCE_KEY) for r in comparison}) > 1
    arms: dict[tuple[str, str], list[dict[str, str]]] = {}
    for r in comparison:
        arms.setdefault((r["config"], arm_name(r, several)), []).append(r)

    mine = learner_name(ours[0]) if ours else "recovery-rl"
    cells = []
    for config in config_order({c for c, _ in arms}):
        for (c, name), rows in arms.items():
            if c != config:
                continue
            for label, column, higher in _COMPARED:
                a, b = (seed_rates(x, c, column, "episodes", None) for x in (ours, rows))
                if not a or not b:
                    continue
                sign = 1.0 if higher else -1.0  # "better": higher, or fewer violations
                pi = probability_of_improvement([sign * v for v in a], [sign * v for v in b])
                v = verdict(pi, 0.5)
                text = {"holds": f"{mine} better", "does not hold": f"{mine} not better"}
                cells.append([c, name, label, iqm_interval([a]), iqm_interval([b]), pi,
                              text.get(v, "inconclusive")])  # fmt: skip
    if not cells:
        return []
    header = ["config", "against", "measure", f"{mine}: IQM [95 %] (n)",
              "against: IQM [95 %] (n)", f"P(a {mine} seed better) [95 %]", "verdict"]  # fmt: skip
    return [
        "Seed by seed (each seed's rate over its training episodes), with 95 % bootstrap "
        "intervals:",
        "",
        *markdown_table(header, cells),
        "",
    ]
