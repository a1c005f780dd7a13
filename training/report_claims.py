"""The paper's claims and their verdicts (holds / does not hold / not tested), computed from the
evaluation's tables (``deploy_summary.csv``) and the sweep's (``summary.csv``, with the mean env
steps of ``trials.csv``):

1. without the layer the agnostic policy violates the flow constraint at deployment settings:
   holds when the agnostic models' no-layer deployment episodes have > 0 flow violations;
2. with the layer no energy constraint is ever violated, for any model: holds when every
   model's layer episodes have 0 tank and 0 flow violations;
3. passivity-aware policies (eb4, eb8) drain the tank more slowly than agnostic at similar
   success: holds when, with the layer (the paper's passivity-ensured deployment, where every
   episode runs until it ends by itself), each of eb4 / eb8 present has a lower drain rate
   (energy used per second of episode) than agnostic and a success rate within
   ``SIMILAR_SUCCESS`` of agnostic's;
4. tighter constraints in training cost successes in training: over every pair of sweep configs
   where one is strictly tighter than the other (enforces a superset of constraints with a
   budget and a flow limit no looser; a self-adaptive ``ad<B>`` / ``ad<B>-ef<F>`` is tighter
   than its fixed twin ``eb<B>`` / ``eb<B>-ef<F>``, see :func:`tighter`), holds when the
   tighter config has no more mean successes than the looser one in every pair and fewer in at
   least one. A sweep of several learners is judged on its Recovery RL rows (the paper's
   learner; without those, on its first learner's).

Config names are ordered with ``maze.config.config_order`` in the claims' texts.
"""

from __future__ import annotations

import math

from maze.config import ExperimentConfig, config_order
from training.config import learner_name

#: Largest difference in success rate (share of episodes) that counts as "similar success".
SIMILAR_SUCCESS = 0.2
#: The passivity-aware configs claim 3 names.
AWARE_CONFIGS = ("eb4", "eb8")

HOLDS, FAILS, UNTESTED = "holds", "does not hold", "not tested"


#: The key under which the report keeps a sweep row's mean env steps per trial.
STEPS_KEY = "_env_steps_mean"


def number(v: str | None) -> float:
    """A CSV cell as a number (NaN for an empty or unreadable one)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def claim_agnostic_flow(deploy: list[dict[str, str]] | None) -> tuple[str, str]:
    rows = [r for r in deploy or [] if r["config"] == "agnostic" and r["mode"] == "no-layer"]
    if not rows:
        return UNTESTED, "no deployment results of an agnostic model without the layer"
    r = rows[0]
    n = int(number(r["violations_flow"]))
    text = (
        f"agnostic without the layer: flow constraint violated in {n} of {r['episodes']} "
        f"episodes ({r['runs']} model(s))"
    )
    return (HOLDS if n > 0 else FAILS), text


def claim_layer_safe(deploy: list[dict[str, str]] | None) -> tuple[str, str]:
    rows = [r for r in deploy or [] if r["mode"] == "layer"]
    if not rows:
        return UNTESTED, "no deployment results with the layer"
    parts, total = [], 0
    for r in rows:
        t, q = int(number(r["violations_tank"])), int(number(r["violations_flow"]))
        total += t + q
        parts.append(f"{r['config']}: {t} tank + {q} flow in {r['episodes']} episodes")
    return (HOLDS if total == 0 else FAILS), "with the layer: " + "; ".join(parts)


def claim_aware_drain(deploy: list[dict[str, str]] | None) -> tuple[str, str]:
    rows = {r["config"]: r for r in deploy or [] if r["mode"] == "layer"}
    aware = [c for c in AWARE_CONFIGS if c in rows]
    if "agnostic" not in rows or not aware:
        return UNTESTED, (
            "needs deployment results with the layer of agnostic and of eb4 or eb8; have "
            f"{sorted(rows) or 'none'}"
        )
    base = rows["agnostic"]
    b_rate, b_succ = number(base["drain_rate"]), number(base["success_rate"])
    parts = [f"agnostic: {b_rate:.4g} J/s, success rate {100 * b_succ:.1f} %"]
    ok = True
    for c in aware:
        rate, succ = number(rows[c]["drain_rate"]), number(rows[c]["success_rate"])
        slower = rate < b_rate
        similar = abs(succ - b_succ) <= SIMILAR_SUCCESS
        ok = ok and slower and similar
        parts.append(
            f"{c}: {rate:.4g} J/s ({'slower' if slower else 'not slower'}), success rate "
            f"{100 * succ:.1f} % ({'similar' if similar else 'not similar'})"
        )
    text = (
        "tank drain rate with the layer (energy used / episode time; similar success: "
        f"within {100 * SIMILAR_SUCCESS:.0f} points): " + "; ".join(parts)
    )
    return (HOLDS if ok else FAILS), text


def _tightness(name: str) -> tuple[frozenset[str], float, float, bool] | None:
    """(enforced constraints, budget [J], flow limit [W, as a positive bound], adaptive) of an
    experiment name; the budget and flow are the outer ones of a self-adaptive tank."""
    try:
        cfg = ExperimentConfig.parse(name)
    except ValueError:
        return None
    budget = cfg.tank.e_up if "tank" in cfg.enforce else math.inf
    flow = -cfg.tank.edot_low if "flow" in cfg.enforce else math.inf
    return cfg.enforce, budget, flow, cfg.adaptive is not None


def tighter(a: str, b: str) -> bool:
    """Config `a` is strictly tighter than `b` (superset of constraints, no looser limits).

    A self-adaptive config (``ad<B>``, ``ad<B>-ef<F>``) is never looser than its fixed twin
    (``eb<B>``, ``eb<B>-ef<F>``): its level and flow limit stay within the twin's tank and are
    tighter out of contact, so ``ad8`` is tighter than ``eb8`` (and than what ``eb8`` is
    tighter than), while a fixed config is never tighter than an adaptive one (its tank is
    looser in free space). Two adaptive configs compare by their outer limits (the same default
    rule, monotone in them)."""
    ta, tb = _tightness(a), _tightness(b)
    if ta is None or tb is None or ta == tb:
        return False
    return ta[0] >= tb[0] and ta[1] <= tb[1] and ta[2] <= tb[2] and ta[3] >= tb[3]


def sweep_learners(sweep: list[dict[str, str]] | None) -> list[str]:
    """The learners of a sweep table in its order ([] for a table without the column)."""
    return list(dict.fromkeys(r["learner"] for r in sweep or [] if r.get("learner")))


def with_env_steps(
    sweep: list[dict[str, str]] | None, trials: list[dict[str, str]] | None
) -> list[dict[str, str]] | None:
    """The sweep rows with the mean env steps their trials ran (`STEPS_KEY`, from
    trials.csv), where the table has them."""
    if not sweep or not trials:
        return sweep
    done: dict[tuple[str, str], list[float]] = {}
    for t in trials:
        key = (learner_name(t), t.get("config", ""))
        done.setdefault(key, []).append(number(t.get("env_steps_done")))
    out = []
    for r in sweep:
        got = done.get((learner_name(r), r.get("config", "")))
        out.append({**r, STEPS_KEY: f"{sum(got) / len(got)}"} if got else dict(r))
    return out


def one_learner(sweep: list[dict[str, str]]) -> tuple[list[dict[str, str]], str | None]:
    """The rows of one learner of a table of several (Recovery RL where it has them, else its
    first learner) and that learner's name; a table of one learner as it is, and None."""
    learners = sweep_learners(sweep)
    if len(learners) <= 1:
        return sweep, None
    pick = "recovery-rl" if "recovery-rl" in learners else learners[0]
    return [r for r in sweep if r.get("learner") == pick], pick


def claim_training_cost(sweep: list[dict[str, str]] | None) -> tuple[str, str]:
    if not sweep:
        return UNTESTED, "no sweep table (SWEEP/summary.csv)"
    sweep, learner = one_learner(sweep)
    verdict, text = _training_cost(sweep)
    return verdict, (f"{learner} trials: {text}" if learner else text)


def _training_cost(sweep: list[dict[str, str]]) -> tuple[str, str]:
    succ = {r["config"]: number(r["successes_mean"]) for r in sweep}
    steps = {r["config"]: number(r.get(STEPS_KEY)) for r in sweep}
    # Configs trained for different lengths (sweep --env-steps-for) compare by rate.
    per_k = len(set(steps.values())) > 1 and not any(math.isnan(v) for v in steps.values())
    if per_k:
        succ = {c: 1000.0 * succ[c] / steps[c] for c in succ}
    what = "successes per 1,000 env steps" if per_k else "successes"
    pairs = [(a, b) for a in succ for b in succ if tighter(a, b)]
    if not pairs:
        return UNTESTED, f"no pair of sweep configs where one is tighter ({sorted(succ)})"
    good = [(a, b) for a, b in pairs if succ[a] <= succ[b]]
    bad = [(a, b) for a, b in pairs if succ[a] > succ[b]]
    text = f"tighter config has no more training {what} in {len(good)} of {len(pairs)} pairs"
    if bad:
        text += "; exceptions: " + ", ".join(
            f"{a} {succ[a]:.1f} > {b} {succ[b]:.1f}" for a, b in bad
        )
    text += (
        f" (mean {what} over seeds: "
        + ", ".join(f"{c} {succ[c]:.1f}" for c in config_order(succ))
        + (
            "; the configs trained for different lengths: "
            + ", ".join(f"{c} {steps[c]:.0f}" for c in config_order(steps))
            if per_k
            else ""
        )
        + ")"
    )
    if not bad and not any(succ[a] < succ[b] for a, b in good):
        text += "; no pair differs, so no cost is seen"
        return FAILS, text
    return (HOLDS if not bad else FAILS), text


CLAIMS = (
    (
        "Without the passivity layer the passivity-agnostic policy violates the energy-flow "
        "constraint at the deployment settings.",
        "deploy",
        claim_agnostic_flow,
    ),
    (
        "With the passivity layer no energy constraint (tank budget, flow) is ever violated, "
        "for any model.",
        "deploy",
        claim_layer_safe,
    ),
    (
        "Passivity-aware policies (Eb4, Eb8) drain the tank more slowly than the agnostic one "
        "at similar success.",
        "deploy",
        claim_aware_drain,
    ),
    (
        "Tighter constraints in training cost successes in training.",
        "sweep",
        claim_training_cost,
    ),
)
