"""The paper's claims on training, decided from the sweep's tables (``summary.csv``,
``trials.csv``, ``counts.csv``) with intervals over the seeds; `training.report_claims` lists
them with the others (`CLAIMS`).

Claim 4, tighter constraints in training cost successes in training: over every pair of sweep
configs where one is strictly tighter than the other (enforces a superset of constraints with
a budget and a flow limit no looser; a self-adaptive ``ad<B>`` / ``ad<B>-ef<F>`` is tighter
than its fixed twin ``eb<B>`` / ``eb<B>-ef<F>``, see :func:`tighter`), the probability that a
seed of the looser config has more training successes than one of the tighter, with its
interval over the seeds. The sub-claims of the paper's Sec. 5.1 and 5.2 (Eb10 against
agnostic, force violations under the flow limit and with the budget, the cost of the flow
limit, Eb4 against Eb8-Ef7) follow. A sweep of several learners is judged on its Recovery RL
rows (the paper's learner; without those, on its first learner's). Configs trained for
different lengths compare within the first env steps they all ran (`_per_seed`).
"""

from __future__ import annotations

import math

import numpy as np

from maze.config import ExperimentConfig, config_order
from training.config import learner_name
from training.intervals import contrast_interval, probability_of_improvement, verdict
from training.verdicts import (
    FAILS,
    HOLDS,
    STEPS_KEY,
    UNTESTED,
    Tables,
    combine,
    number,
    pi_text,
)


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


def claim_training_cost(data: Tables) -> tuple[str, str]:
    sweep = data.get("sweep")
    if not sweep:
        return UNTESTED, "no sweep table (SWEEP/summary.csv)"
    sweep, learner = one_learner(sweep)
    trials = data.get("trials") or []
    if learner:
        trials = [t for t in trials if learner_name(t) == learner]
    verdict_, text = _training_cost(sweep, trials, data.get("counts"))
    return verdict_, (f"{learner} trials: {text}" if learner else text)


def _per_seed(
    sweep: list[dict[str, str]],
    trials: list[dict[str, str]] | None,
    key: str,
    counts: list[dict[str, str]] | None = None,
) -> tuple[dict[str, list[float]], dict[str, float], str]:
    """Each sweep config's per-seed value of a trials.csv column (`key`), its mean over the
    seeds, and the words for the unit after the quantity's name ("" for whole trials).

    Where the configs trained for different lengths (``sweep --env-steps-for``), a longer one
    has had more steps to succeed (or to violate) in: with the sweep's cumulative counts
    (``counts.csv``) each seed's value is its count within the first L env steps, L the
    shortest config's length ("in the first L env steps"); without them, per 1,000 env steps
    of the whole trial ("per 1,000 env steps", which favours the configs that trained past
    their learning phase)."""
    configs = [r["config"] for r in sweep]
    steps = {r["config"]: number(r.get(STEPS_KEY)) for r in sweep}
    differ = len(set(steps.values())) > 1 and not any(math.isnan(v) for v in steps.values())
    if differ:
        common = _at_common_length(configs, trials or [], counts or [], key)
        if common is not None:
            return common
    seeds: dict[str, list[float]] = {c: [] for c in configs}
    for t in trials or []:
        if t.get("config") in seeds:
            v = number(t.get(key))
            if differ:
                v = 1000.0 * v / number(t.get("env_steps_done"))
            if not math.isnan(v):
                seeds[t["config"]].append(v)
    mean = {r["config"]: number(r.get(key + "_mean")) for r in sweep}
    if differ:
        mean = {c: 1000.0 * mean[c] / steps[c] for c in mean}
    return seeds, mean, " per 1,000 env steps" if differ else ""


def _at_common_length(
    configs: list[str], trials: list[dict[str, str]], counts: list[dict[str, str]], key: str
) -> tuple[dict[str, list[float]], dict[str, float], str] | None:
    """`_per_seed` within the first L env steps of every trial (L: the shortest trial's last
    count), from the cumulative counts; None where a trial has none."""

    def ident(r: dict[str, str]) -> tuple[str, str, str, str]:
        return (learner_name(r), r.get("variant", ""), r.get("config", ""), str(r.get("seed")))

    wanted = [ident(t) for t in trials if t.get("config") in configs]
    rows: dict[tuple[str, str, str, str], list[dict[str, str]]] = {}
    for r in counts:
        if key in r:
            rows.setdefault(ident(r), []).append(r)
    if not wanted or any(w not in rows for w in wanted):
        return None
    length = min(max(int(float(r["env_steps"])) for r in rows[w]) for w in wanted)
    seeds: dict[str, list[float]] = {c: [] for c in configs}
    for w in wanted:
        within = [r for r in rows[w] if int(float(r["env_steps"])) <= length]
        last = max(within, key=lambda r: int(float(r["env_steps"])))
        seeds[w[2]].append(float(last[key]))
    mean = {c: float(np.mean(v)) if v else math.nan for c, v in seeds.items()}
    return seeds, mean, f" in the first {length:,} env steps"


def _training_cost(
    sweep: list[dict[str, str]],
    trials: list[dict[str, str]] | None = None,
    counts: list[dict[str, str]] | None = None,
) -> tuple[str, str]:
    """Claim 4 over every pair of configs where one is tighter: per pair, the probability that
    a seed of the looser config has more training successes than a seed of the tighter one
    (per 1,000 env steps where the configs trained for different lengths), with its bootstrap
    interval over the seeds of ``trials.csv``, and its verdict at 0.5; the claim's verdict
    from the pairs' (`combine`). Without per-seed values there is no interval: inconclusive."""
    configs = [r["config"] for r in sweep]
    steps = {r["config"]: number(r.get(STEPS_KEY)) for r in sweep}
    seeds, mean, unit = _per_seed(sweep, trials, "successes", counts)
    what = "successes" + unit
    per_k = unit != ""
    pairs = [(a, b) for a in configs for b in configs if tighter(a, b)]
    if not pairs:
        return UNTESTED, f"no pair of sweep configs where one is tighter ({sorted(configs)})"
    verdicts, parts = [], []
    for a, b in pairs:
        pi = probability_of_improvement(seeds[b], seeds[a])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        if v != HOLDS:
            parts.append(f"{a} {mean[a]:.1f} vs {b} {mean[b]:.1f}: P({b} > {a}) {pi} ({v})")
    held = sum(v == HOLDS for v in verdicts)
    n = sorted({len(seeds[c]) for c in configs})
    text = (
        f"the looser config has more training {what} (probability of improvement above 0.5, "
        f"95 % bootstrap interval over {'/'.join(map(str, n))} seeds per config) in {held} of "
        f"{len(pairs)} pairs"
    )
    if parts:
        text += "; the others: " + "; ".join(parts)
    text += (
        f" (mean {what} over seeds: "
        + ", ".join(f"{c} {mean[c]:.1f}" for c in config_order(mean))
        + (
            "; the configs trained for different lengths: "
            + ", ".join(f"{c} {steps[c]:.0f}" for c in config_order(steps))
            if per_k
            else ""
        )
        + ")"
    )
    return combine(verdicts), text


# -- the paper's sub-claims on training (its Sec. 5.1) and on the model test (Table 3) ------


def budget_only(name: str) -> float | None:
    """The budget [J] of a fixed-tank config that enforces the budget and not the flow (eb<B>),
    ``inf`` for agnostic (no budget), None for any other config."""
    try:
        cfg = ExperimentConfig.parse(name)
    except ValueError:
        return None
    if cfg.adaptive is not None:
        return None
    if cfg.enforce == frozenset({"force"}):
        return math.inf
    if cfg.enforce == frozenset({"force", "tank"}):
        return cfg.tank.e_up
    return None


def flow_twin(name: str) -> str | None:
    """The budget-only twin (eb<B>) of a fixed flow-limited config (eb<B>-ef<F>), else None."""
    try:
        cfg = ExperimentConfig.parse(name)
    except ValueError:
        return None
    if cfg.adaptive is not None or "flow" not in cfg.enforce:
        return None
    return f"eb{cfg.tank.e_up:g}"


def _recovery_trials(data: Tables) -> tuple[list[dict[str, str]], list[dict[str, str]], str]:
    """The sweep rows and trials of the report's learner (`one_learner`) and a prefix naming
    it where the sweep has several."""
    sweep, learner = one_learner(data.get("sweep") or [])
    trials = data.get("trials") or []
    if learner:
        trials = [t for t in trials if learner_name(t) == learner]
    return sweep, trials, (f"{learner} trials: " if learner else "")


def claim_eb10_outperforms(data: Tables) -> tuple[str, str]:
    """Eb10 has more training successes than agnostic: the probability that a seed of eb10
    has more (per 1,000 env steps where their lengths differ) than one of agnostic, above 0.5."""
    sweep, trials, prefix = _recovery_trials(data)
    have = {r["config"] for r in sweep}
    if not {"eb10", "agnostic"} <= have:
        have_text = config_order(have) or "none"
        return UNTESTED, f"needs eb10 and agnostic in the sweep; have {have_text}"
    pair = [r for r in sweep if r["config"] in ("eb10", "agnostic")]  # at their own length
    seeds, mean, unit = _per_seed(pair, trials, "successes", data.get("counts"))
    pi = probability_of_improvement(seeds["eb10"], seeds["agnostic"])
    v = verdict(pi, 0.5)
    what = "training successes" + unit
    return v, (
        f"{prefix}{what}: eb10 {mean['eb10']:.1f}, agnostic {mean['agnostic']:.1f} (means over "
        f"{len(seeds['eb10'])} and {len(seeds['agnostic'])} seeds); "
        + pi_text("eb10", "agnostic", pi, v)
    )


def claim_flow_ends_force(data: Tables) -> tuple[str, str]:
    """With the flow constraint no training episode violates the force limit: holds when every
    seed of every fixed flow-limited config has 0 force violations, does not hold otherwise;
    the text sets each beside its budget-only twin (eb<B>)."""
    sweep, trials, prefix = _recovery_trials(data)
    flows = [r["config"] for r in sweep if flow_twin(r["config"])]
    if not flows:
        return UNTESTED, "no flow-limited config (eb<B>-ef<F>) in the sweep"
    seeds, _, _ = _per_seed(sweep, trials, "violations_force", data.get("counts"))
    # The counts themselves (one length for every config: no rates) for the totals.
    raw, _, _ = _per_seed([{**r, STEPS_KEY: "1"} for r in sweep], trials, "violations_force")
    parts, zero = [], True
    for c in config_order(flows):
        total = int(sum(raw[c]))
        zero = zero and total == 0 and bool(raw[c])
        twin = flow_twin(c)
        part = f"{c}: {total} force violations in {len(raw[c])} seeds"
        if twin in seeds:
            pi = probability_of_improvement(seeds[twin], seeds[c])
            part += f" ({twin}: {int(sum(raw[twin]))}; {pi_text(twin, c, pi, verdict(pi, 0.5))})"
        parts.append(part)
    return (HOLDS if zero else FAILS), prefix + "training episodes: " + "; ".join(parts)


def claim_budget_cuts_force(data: Tables) -> tuple[str, str]:
    """Force violations in training fall as the budget gets smaller: over every pair of
    budget-only configs (agnostic as the budget without end), the probability that a seed of
    the larger budget has more force violations than one of the smaller, above 0.5."""
    sweep, trials, prefix = _recovery_trials(data)
    budgets = {r["config"]: b for r in sweep if (b := budget_only(r["config"])) is not None}
    pairs = [(a, b) for a in budgets for b in budgets if budgets[a] < budgets[b]]
    if not pairs:
        return UNTESTED, f"needs two of agnostic and eb<B> in the sweep; have {sorted(budgets)}"
    seeds, mean, unit = _per_seed(sweep, trials, "violations_force", data.get("counts"))
    verdicts, parts = [], []
    for a, b in sorted(pairs, key=lambda p: (budgets[p[1]], budgets[p[0]])):
        pi = probability_of_improvement(seeds[b], seeds[a])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        if v != HOLDS:
            parts.append(pi_text(b, a, pi, v))
    what = "force violations" + unit
    text = (
        f"{prefix}the larger budget has more training {what} in "
        f"{sum(v == HOLDS for v in verdicts)} of {len(pairs)} pairs"
        + ("; the others: " + "; ".join(parts) if parts else "")
        + " (means: "
        + ", ".join(f"{c} {mean[c]:.1f}" for c in config_order(budgets))
        + ")"
    )
    return combine(verdicts), text


def claim_flow_costs_more(data: Tables) -> tuple[str, str]:
    """The flow constraint costs more training successes than the budget does: for each fixed
    flow-limited config eb<B>-ef<F>, the drop in mean successes from eb<B> to it, less the drop
    from agnostic to eb<B> (``2 eb<B> - agnostic - eb<B>-ef<F>``), with its stratified bootstrap
    interval over the seeds, above 0."""
    sweep, trials, prefix = _recovery_trials(data)
    have = {r["config"] for r in sweep}
    flows = [c for c in config_order(have) if flow_twin(c) in have and "agnostic" in have]
    if not flows:
        return UNTESTED, (
            "needs agnostic, eb<B> and eb<B>-ef<F> in the sweep; have "
            f"{config_order(have) or 'none'}"
        )
    seeds, mean, unit = _per_seed(sweep, trials, "successes", data.get("counts"))
    verdicts, parts = [], []
    for c in flows:
        twin = str(flow_twin(c))
        ci = contrast_interval([seeds[twin], seeds["agnostic"], seeds[c]], [2.0, -1.0, -1.0])
        v = verdict(ci, 0.0)
        verdicts.append(v)
        parts.append(
            f"{c}: drop by c_ef {mean[twin] - mean[c]:.1f} against drop by c_eb "
            f"{mean['agnostic'] - mean[twin]:.1f}, difference {ci} ({v})"
        )
    what = "successes" + unit
    return combine(verdicts), f"{prefix}mean training {what}: " + "; ".join(parts)


def claim_eb4_fewer_than_flow(data: Tables) -> tuple[str, str]:
    """Eb4 had fewer training successes than Eb8-Ef7 (the paper's Sec. 5.2, on its model
    test): the probability that a seed of eb8-ef7 has more training successes than one of
    eb4, above 0.5."""
    sweep, trials, prefix = _recovery_trials(data)
    have = {r["config"] for r in sweep}
    if not {"eb4", "eb8-ef7"} <= have:
        return UNTESTED, f"needs eb4 and eb8-ef7 in the sweep; have {config_order(have) or 'none'}"
    pair = [r for r in sweep if r["config"] in ("eb4", "eb8-ef7")]  # at their own length
    seeds, mean, unit = _per_seed(pair, trials, "successes", data.get("counts"))
    pi = probability_of_improvement(seeds["eb8-ef7"], seeds["eb4"])
    v = verdict(pi, 0.5)
    return v, (
        f"{prefix}training successes{unit}: eb4 {mean['eb4']:.1f}, eb8-ef7 "
        f"{mean['eb8-ef7']:.1f} (means over {len(seeds['eb4'])} and {len(seeds['eb8-ef7'])} "
        "seeds); " + pi_text("eb8-ef7", "eb4", pi, v)
    )
