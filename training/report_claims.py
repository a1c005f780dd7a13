"""The paper's claims and their verdicts, computed from the evaluation's tables
(``deploy_summary.csv``, ``deploy_runs.csv``) and the sweep's (``summary.csv``, ``trials.csv``).
A verdict is "holds", "does not hold", "inconclusive" (the intervals leave it open: too few
seeds, or too close) or "not tested" (no data), and its text names the seeds it rests on:

1. without the layer the agnostic policy violates the flow constraint at deployment settings:
   holds when the agnostic models' no-layer deployment episodes have > 0 flow violations (one
   is an existence proof; the text gives the rate with its Wilson interval);
2. with the layer no energy constraint is ever violated, for any model: holds when every
   model's layer episodes have 0 tank and 0 flow violations (the text gives the Wilson upper
   bound of the rate this shows);
3. passivity-aware policies (eb4, eb8) drain the tank more slowly than agnostic at similar
   success: with the layer (the paper's passivity-ensured deployment, where every episode runs
   until it ends by itself), per aware config the probability that an agnostic model drains
   faster (energy used per second of episode) than an aware one, with its bootstrap interval
   over the models, at a success rate within ``SIMILAR_SUCCESS`` of agnostic's;
4. tighter constraints in training cost successes in training: over every pair of sweep configs
   where one is strictly tighter than the other (enforces a superset of constraints with a
   budget and a flow limit no looser; a self-adaptive ``ad<B>`` / ``ad<B>-ef<F>`` is tighter
   than its fixed twin ``eb<B>`` / ``eb<B>-ef<F>``, see :func:`tighter`), the probability that
   a seed of the looser config has more training successes than one of the tighter, with its
   interval over the seeds. A sweep of several learners is judged on its Recovery RL rows
   (the paper's learner; without those, on its first learner's).

A claim of several parts (configs, pairs) holds when every part holds, does not hold when one
part does not, and is inconclusive otherwise (`combine`). Config names are ordered with
``maze.config.config_order`` in the claims' texts.
"""

from __future__ import annotations

import math

import numpy as np

from maze.config import ExperimentConfig, config_order
from training.config import learner_name
from training.intervals import (
    contrast_interval,
    iqm,
    iqm_interval,
    probability_of_improvement,
    verdict,
    wilson,
)

#: Largest difference in success rate (share of episodes) that counts as "similar success".
SIMILAR_SUCCESS = 0.2
#: The passivity-aware configs claim 3 names.
AWARE_CONFIGS = ("eb4", "eb8")

HOLDS, FAILS, INCONCLUSIVE, UNTESTED = "holds", "does not hold", "inconclusive", "not tested"

#: The tables the claims read, by name: ``deploy`` (deploy_summary.csv), ``deploy_runs``
#: (deploy_runs.csv: one row per model and mode), ``sweep`` (summary.csv, with each row's
#: mean env steps) and ``trials`` (trials.csv: one row per seed).
Tables = dict[str, list[dict[str, str]] | None]


#: The key under which the report keeps a sweep row's mean env steps per trial.
STEPS_KEY = "_env_steps_mean"


def number(v: str | None) -> float:
    """A CSV cell as a number (NaN for an empty or unreadable one)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def claim_agnostic_flow(data: Tables) -> tuple[str, str]:
    deploy = data.get("deploy")
    rows = [r for r in deploy or [] if r["config"] == "agnostic" and r["mode"] == "no-layer"]
    if not rows:
        return UNTESTED, "no deployment results of an agnostic model without the layer"
    r = rows[0]
    n, episodes = int(number(r["violations_flow"])), int(number(r["episodes"]))
    rate = wilson(min(n, episodes), episodes)
    text = (
        f"agnostic without the layer: flow constraint violated in {n} of {r['episodes']} "
        f"episodes (rate {rate}, Wilson 95 %; {_seeds(int(number(r['runs'])))})"
    )
    # One violation shows that the policy violates it: no interval is needed to hold.
    return (HOLDS if n > 0 else FAILS), text


def claim_layer_safe(data: Tables) -> tuple[str, str]:
    rows = [r for r in data.get("deploy") or [] if r["mode"] == "layer"]
    if not rows:
        return UNTESTED, "no deployment results with the layer"
    parts, total, episodes = [], 0, 0
    for r in rows:
        t, q = int(number(r["violations_tank"])), int(number(r["violations_flow"]))
        total += t + q
        episodes += int(number(r["episodes"]))
        models = f" ({_seeds(int(number(r['runs'])))})" if r.get("runs") else ""
        parts.append(f"{r['config']}: {t} tank + {q} flow in {r['episodes']} episodes{models}")
    text = "with the layer: " + "; ".join(parts)
    if total == 0 and episodes:
        upper = wilson(0, episodes).high
        text += f" (violation rate below {100 * upper:.2g} % per episode, Wilson 95 %)"
    return (HOLDS if total == 0 else FAILS), text


def claim_aware_drain(data: Tables) -> tuple[str, str]:
    """Claim 3: from the efficiency experiment where there is one (`claim_aware_efficiency`),
    else from the drain rates of the deployment (`claim_aware_drain_rate`)."""
    if data.get("efficiency_claims"):
        return claim_aware_efficiency(data)
    return claim_aware_drain_rate(data)


def claim_aware_efficiency(data: Tables) -> tuple[str, str]:
    """Claim 3 from the efficiency experiment (``efficiency_claims.csv``, `training.efficiency`):
    "holds" when every aware config commands less power than agnostic in every setting,
    "does not hold" when one commands more in one, else "inconclusive"; the energy-per-metre
    verdicts per setting are reported beside it (behind a binding flow limit every policy
    drains at the cap, so that figure measures speed there)."""
    rows = data.get("efficiency_claims") or []
    aware = [c for c in AWARE_CONFIGS if any(r["config"] == c for r in rows)]
    if not aware:
        return UNTESTED, f"the efficiency experiment has no aware config ({AWARE_CONFIGS})"
    verdicts, parts = [], []
    for c in aware:
        mine = [r for r in rows if r["config"] == c]
        power = [r for r in mine if r["metric"] == "commanded_power_w"]
        v = combine([r["verdict"] for r in power])
        verdicts.append(v)
        p_low = min(number(r["p_ci_low"]) for r in power)
        energy = ", ".join(
            f"{'no flow limit' if r['flow'] == 'none' else r['flow'] + ' W'} at "
            f"{number(r['budget']):g} J: {r['verdict']}"
            for r in mine
            if r["metric"] == "energy_per_m"
        )
        parts.append(
            f"{c}: commands less power than agnostic in {sum(r['verdict'] == HOLDS for r in power)}"
            f" of {len(power)} settings (lowest lower bound of P(lower) {p_low:.2f}; {v}); "
            f"less energy per metre: {energy}"
        )
    text = (
        "behind the layer over tank budgets and flow limits, paired episodes, the seed as the "
        "unit (docs/results/efficiency): " + "; ".join(parts)
    )
    return combine(verdicts), text


def claim_aware_drain_rate(data: Tables) -> tuple[str, str]:
    """Claim 3 from each model's drain rate with the layer (``deploy_runs.csv``): for each
    aware config, the probability that an agnostic model drains faster than an aware one, with
    its bootstrap interval; "holds" when it is above 0.5 for every aware config at similar
    success (IQM success rates within `SIMILAR_SUCCESS`), "does not hold" when one is below
    0.5 or the success is not similar, else "inconclusive"."""
    runs = [r for r in data.get("deploy_runs") or [] if r.get("mode") == "layer"]
    by: dict[str, list[dict[str, str]]] = {}
    for r in runs:
        by.setdefault(r["config"], []).append(r)
    aware = [c for c in AWARE_CONFIGS if c in by]
    if "agnostic" not in by or not aware:
        return UNTESTED, (
            "needs each model's deployment with the layer (deploy_runs.csv) of agnostic and of "
            f"eb4 or eb8; have {sorted(by) or 'none'}"
        )

    def values(config: str, key: str) -> list[float]:
        return [v for r in by[config] if not math.isnan(v := number(r[key]))]

    def success(config: str) -> list[float]:
        return [number(r["successes"]) / max(1.0, number(r["episodes"])) for r in by[config]]

    base_rate, base_succ = values("agnostic", "drain_rate"), float(iqm(success("agnostic")))
    parts = [f"agnostic: {iqm_interval([base_rate])} J/s, success rate {100 * base_succ:.1f} %"]
    verdicts = []
    for c in aware:
        pi = probability_of_improvement(base_rate, values(c, "drain_rate"))
        succ = float(iqm(success(c)))
        similar = abs(succ - base_succ) <= SIMILAR_SUCCESS
        v = verdict(pi, 0.5) if similar else FAILS
        verdicts.append(v)
        parts.append(
            f"{c}: {iqm_interval([values(c, 'drain_rate')])} J/s, P(agnostic drains faster) "
            f"{pi} ({v}), success rate {100 * succ:.1f} % "
            f"({'similar' if similar else 'not similar'})"
        )
    text = (
        "tank drain rate with the layer per model (energy used / episode time), IQM [95 % "
        f"bootstrap interval] (n: models); similar success: within {100 * SIMILAR_SUCCESS:.0f} "
        "points: " + "; ".join(parts)
    )
    return combine(verdicts), text


def combine(verdicts: list[str]) -> str:
    """The verdict of a claim made of parts: "does not hold" when a part does not, "holds"
    when every part holds, else "inconclusive"."""
    if FAILS in verdicts:
        return FAILS
    if verdicts and all(v == HOLDS for v in verdicts):
        return HOLDS
    return INCONCLUSIVE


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


def _budget_only(name: str) -> float | None:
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


def _flow_twin(name: str) -> str | None:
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


def _pi_text(a: str, b: str, pi: object, v: str) -> str:
    return f"P({a} > {b}) {pi} ({v})"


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
        + _pi_text("eb10", "agnostic", pi, v)
    )


def claim_flow_ends_force(data: Tables) -> tuple[str, str]:
    """With the flow constraint no training episode violates the force limit: holds when every
    seed of every fixed flow-limited config has 0 force violations, does not hold otherwise;
    the text sets each beside its budget-only twin (eb<B>)."""
    sweep, trials, prefix = _recovery_trials(data)
    flows = [r["config"] for r in sweep if _flow_twin(r["config"])]
    if not flows:
        return UNTESTED, "no flow-limited config (eb<B>-ef<F>) in the sweep"
    seeds, _, _ = _per_seed(sweep, trials, "violations_force", data.get("counts"))
    # The counts themselves (one length for every config: no rates) for the totals.
    raw, _, _ = _per_seed([{**r, STEPS_KEY: "1"} for r in sweep], trials, "violations_force")
    parts, zero = [], True
    for c in config_order(flows):
        total = int(sum(raw[c]))
        zero = zero and total == 0 and bool(raw[c])
        twin = _flow_twin(c)
        part = f"{c}: {total} force violations in {len(raw[c])} seeds"
        if twin in seeds:
            pi = probability_of_improvement(seeds[twin], seeds[c])
            part += f" ({twin}: {int(sum(raw[twin]))}; {_pi_text(twin, c, pi, verdict(pi, 0.5))})"
        parts.append(part)
    return (HOLDS if zero else FAILS), prefix + "training episodes: " + "; ".join(parts)


def claim_budget_cuts_force(data: Tables) -> tuple[str, str]:
    """Force violations in training fall as the budget gets smaller: over every pair of
    budget-only configs (agnostic as the budget without end), the probability that a seed of
    the larger budget has more force violations than one of the smaller, above 0.5."""
    sweep, trials, prefix = _recovery_trials(data)
    budgets = {r["config"]: b for r in sweep if (b := _budget_only(r["config"])) is not None}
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
            parts.append(_pi_text(b, a, pi, v))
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
    flows = [c for c in config_order(have) if _flow_twin(c) in have and "agnostic" in have]
    if not flows:
        return UNTESTED, (
            "needs agnostic, eb<B> and eb<B>-ef<F> in the sweep; have "
            f"{config_order(have) or 'none'}"
        )
    seeds, mean, unit = _per_seed(sweep, trials, "successes", data.get("counts"))
    verdicts, parts = [], []
    for c in flows:
        twin = str(_flow_twin(c))
        ci = contrast_interval([seeds[twin], seeds["agnostic"], seeds[c]], [2.0, -1.0, -1.0])
        v = verdict(ci, 0.0)
        verdicts.append(v)
        parts.append(
            f"{c}: drop by c_ef {mean[twin] - mean[c]:.1f} against drop by c_eb "
            f"{mean['agnostic'] - mean[twin]:.1f}, difference {ci} ({v})"
        )
    what = "successes" + unit
    return combine(verdicts), f"{prefix}mean training {what}: " + "; ".join(parts)


def _model_test_seeds(data: Tables, key: str) -> dict[str, list[float]]:
    """Each config's per-seed model-test values of a model_test_runs.csv column, for the
    report's learner (Recovery RL where the runs have several learners)."""
    runs = data.get("model_test_runs") or []
    learners = list(dict.fromkeys(learner_name(r) for r in runs))
    pick = "recovery-rl" if "recovery-rl" in learners else (learners[0] if learners else None)
    out: dict[str, list[float]] = {}
    for r in runs:
        if learner_name(r) == pick and not math.isnan(v := number(r.get(key))):
            out.setdefault(r["config"], []).append(v)
    return out


def claim_agnostic_best_model_test(data: Tables) -> tuple[str, str]:
    """Agnostic has the highest model-test success: holds when it beats every other config
    (probability that its seed succeeds more often, above 0.5), does not hold when one beats
    it, else inconclusive."""
    seeds = _model_test_seeds(data, "successes")
    others = [c for c in config_order(seeds) if c != "agnostic"]
    if "agnostic" not in seeds or not others:
        return UNTESTED, (
            "needs the model test of agnostic and another config (model_test_runs.csv); have "
            f"{config_order(seeds) or 'none'}"
        )
    verdicts, parts = [], []
    for c in others:
        pi = probability_of_improvement(seeds["agnostic"], seeds[c])
        if verdict(pi, 0.5, higher_holds=False) == HOLDS:
            v = FAILS  # c succeeds more often than agnostic
        else:
            v = HOLDS if verdict(pi, 0.5) == HOLDS else INCONCLUSIVE
        verdicts.append(v)
        parts.append(_pi_text("agnostic", c, pi, v))
    mean = {c: sum(v) / len(v) for c, v in seeds.items()}
    return combine(verdicts), (
        "model-test successes per seed of 100, means: "
        + ", ".join(f"{c} {mean[c]:.1f} (n={len(seeds[c])})" for c in config_order(seeds))
        + "; "
        + "; ".join(parts)
    )


def claim_small_tank_violates(data: Tables) -> tuple[str, str]:
    """A smaller tank gives more tank violations in the model test (the paper: Eb4 26, Eb8 0):
    over every pair of budget-only configs eb<B>, the probability that a seed of the smaller
    budget has more model-test episodes ending on the budget than one of the larger."""
    seeds = _model_test_seeds(data, "violations_tank")
    budgets = {c: b for c in seeds if (b := _budget_only(c)) is not None and math.isfinite(b)}
    pairs = [(a, b) for a in budgets for b in budgets if budgets[a] < budgets[b]]
    if not pairs:
        return UNTESTED, f"needs two eb<B> configs' model tests; have {sorted(budgets) or 'none'}"
    verdicts, parts = [], []
    for a, b in sorted(pairs, key=lambda p: (budgets[p[0]], budgets[p[1]])):
        pi = probability_of_improvement(seeds[a], seeds[b])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        parts.append(_pi_text(a, b, pi, v))
    totals = ", ".join(f"{c} {int(sum(seeds[c]))}" for c in config_order(budgets))
    return combine(verdicts), (
        f"model-test tank violations summed over seeds: {totals}; " + "; ".join(parts)
    )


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
        "seeds); " + _pi_text("eb8-ef7", "eb4", pi, v)
    )


def _layer_seeds(data: Tables, key: str) -> dict[str, list[float]]:
    """Each config's per-seed values of a deploy_runs.csv column with the layer."""
    out: dict[str, list[float]] = {}
    for r in data.get("deploy_runs") or []:
        if r.get("mode") == "layer" and not math.isnan(v := number(r.get(key))):
            out.setdefault(r["config"], []).append(v)
    return out


def claim_eb4_most_efficient(data: Tables) -> tuple[str, str]:
    """Eb4 is the most energy-efficient policy in deployment (Sec. 5.3): behind the layer at
    the deployment settings, for every other config the probability that an eb4 seed uses less
    energy per episode than one of it, above 0.5 (every episode of these models ends at the
    exit, so this is the energy per success)."""
    seeds = _layer_seeds(data, "mean_energy_used")
    if "eb4" not in seeds or len(seeds) < 2:
        return UNTESTED, f"needs eb4 and another config deployed; have {sorted(seeds) or 'none'}"
    verdicts, parts = [], []
    for c in config_order(seeds):
        if c == "eb4":
            continue
        pi = probability_of_improvement([-x for x in seeds["eb4"]], [-x for x in seeds[c]])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        parts.append(f"P(eb4 uses less than {c}) {pi} ({v})")
    means = ", ".join(f"{c} {np.mean(seeds[c]):.2f}" for c in config_order(seeds))
    return combine(verdicts), (
        f"energy per episode behind the layer [J], means over seeds: {means}; " + "; ".join(parts)
    )


def claim_eb8_as_fast(data: Tables) -> tuple[str, str]:
    """Eb8 reaches the exit slightly faster than agnostic behind the layer (Sec. 5.3, its
    completion-time histogram): the probability that an eb8 seed's mean episode is shorter
    than an agnostic one's, above 0.5."""
    seeds = _layer_seeds(data, "mean_duration_s")
    if not {"eb8", "agnostic"} <= set(seeds):
        return UNTESTED, f"needs eb8 and agnostic deployed; have {sorted(seeds) or 'none'}"
    pi = probability_of_improvement([-x for x in seeds["eb8"]], [-x for x in seeds["agnostic"]])
    v = verdict(pi, 0.5)
    return v, (
        f"mean episode duration behind the layer: eb8 {np.mean(seeds['eb8']):.2f} s, agnostic "
        f"{np.mean(seeds['agnostic']):.2f} s (over {len(seeds['eb8'])} and "
        f"{len(seeds['agnostic'])} seeds); P(eb8 faster) {pi} ({v})"
    )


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
    (
        "Eb10 outperforms the agnostic run in training successes (Sec. 5.1).",
        "sweep",
        claim_eb10_outperforms,
    ),
    (
        "With the flow constraint (c_ef) the force constraint is no longer violated in "
        "training (Sec. 5.1).",
        "sweep",
        claim_flow_ends_force,
    ),
    (
        "Force violations in training decrease as the energy budget gets smaller (Sec. 5.1).",
        "sweep",
        claim_budget_cuts_force,
    ),
    (
        "The flow constraint costs more training successes than the budget alone (Sec. 5.1).",
        "sweep",
        claim_flow_costs_more,
    ),
    (
        "The agnostic policy reaches the highest model-test success rate (Table 3).",
        "model-test",
        claim_agnostic_best_model_test,
    ),
    (
        "A smaller tank gives more tank violations in the model test: Eb4 more than Eb8 (Table 3).",
        "model-test",
        claim_small_tank_violates,
    ),
    (
        "Eb4 had fewer training successes than Eb8-Ef7 (Sec. 5.2).",
        "sweep",
        claim_eb4_fewer_than_flow,
    ),
    (
        "Eb4 is the most energy-efficient policy in deployment (Sec. 5.3).",
        "deploy",
        claim_eb4_most_efficient,
    ),
    (
        "Eb8 reaches the exit slightly faster than agnostic in deployment (Sec. 5.3).",
        "deploy",
        claim_eb8_as_fast,
    ),
)
