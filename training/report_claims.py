"""The paper's claims and their verdicts (`CLAIMS`, in the report's order), and those decided
from the evaluation's tables (``deploy_summary.csv``, ``deploy_runs.csv``,
``model_test_runs.csv``, ``efficiency_claims.csv``); the claims on training are in
`training.training_claims`. A verdict is "holds", "does not hold", "inconclusive" (the
intervals leave it open: too few seeds, or too close) or "not tested" (no data), and its text
names the seeds it rests on:

1. without the layer the agnostic policy violates the flow constraint at deployment settings:
   holds when the agnostic models' no-layer deployment episodes have > 0 flow violations (one
   is an existence proof; the text gives the rate with its Wilson interval);
2. with the layer no energy constraint is ever violated, for any model: holds when every
   model's layer episodes have 0 tank and 0 flow violations (the text gives the Wilson upper
   bound of the rate this shows);
3. passivity-aware policies (eb4, eb8) drain the tank more slowly than agnostic at similar
   success: from the efficiency experiment where there is one, else with the layer (the
   paper's passivity-ensured deployment, where every episode runs until it ends by itself),
   per aware config the probability that an agnostic model drains faster (energy used per
   second of episode) than an aware one, with its bootstrap interval over the models, at a
   success rate within ``SIMILAR_SUCCESS`` of agnostic's;

then the model test's claims (Table 3) and the deployment's (Sec. 5.3). A claim of several
parts combines them with `training.verdicts.combine`. Config names are ordered with
``maze.config.config_order`` in the claims' texts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from maze.config import config_order
from training.config import learner_name
from training.intervals import (
    iqm,
    iqm_interval,
    probability_of_improvement,
    verdict,
    wilson,
)
from training.training_claims import (
    budget_only,
    claim_budget_cuts_force,
    claim_eb4_fewer_than_flow,
    claim_eb10_outperforms,
    claim_flow_costs_more,
    claim_flow_ends_force,
    claim_training_cost,
)
from training.verdicts import (
    FAILS,
    HOLDS,
    INCONCLUSIVE,
    UNTESTED,
    Tables,
    combine,
    number,
    pi_text,
)

#: Largest difference in success rate (share of episodes) that counts as "similar success".
SIMILAR_SUCCESS = 0.2
#: The passivity-aware configs claim 3 names.
AWARE_CONFIGS = ("eb4", "eb8")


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
    return combine(verdicts), text + _shaping_words(data.get("shaping_effects") or [])


def _shaping_words(effects: list[dict[str, Any]]) -> str:
    """What the 2 x 2 of constraint and reward shaping (`training.shaping`) says of the
    commanded power: in how many settings each factor alone lowers it; "" without the 2 x 2."""
    power = [e for e in effects if e["figure"] == "commanded_power_w"]
    if not power:
        return ""

    def lowers(prefix: str) -> str:
        mine = [e for e in power if e["effect"].startswith(prefix)]
        return f"{sum(e['words'] == 'lowers' for e in mine)} of {len(mine)}"

    return (
        "; the 2 x 2 of constraint and reward shaping (agnostic and the aware config, each "
        "trained with and without the energy cost): the training constraint alone lowers the "
        f"commanded power in {lowers('constraint')} settings, the energy cost in the reward "
        f"in {lowers('shaping')}"
    )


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
        parts.append(pi_text("agnostic", c, pi, v))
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
    budgets = {c: b for c in seeds if (b := budget_only(c)) is not None and math.isfinite(b)}
    pairs = [(a, b) for a in budgets for b in budgets if budgets[a] < budgets[b]]
    if not pairs:
        return UNTESTED, f"needs two eb<B> configs' model tests; have {sorted(budgets) or 'none'}"
    verdicts, parts = [], []
    for a, b in sorted(pairs, key=lambda p: (budgets[p[0]], budgets[p[1]])):
        pi = probability_of_improvement(seeds[a], seeds[b])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        parts.append(pi_text(a, b, pi, v))
    totals = ", ".join(f"{c} {int(sum(seeds[c]))}" for c in config_order(budgets))
    return combine(verdicts), (
        f"model-test tank violations summed over seeds: {totals}; " + "; ".join(parts)
    )


def _layer_seeds(data: Tables, key: str) -> dict[str, list[float]]:
    """Each config's per-seed values of a deploy_runs.csv column with the layer."""
    out: dict[str, list[float]] = {}
    for r in data.get("deploy_runs") or []:
        if r.get("mode") == "layer" and not math.isnan(v := number(r.get(key))):
            out.setdefault(r["config"], []).append(v)
    return out


#: The share of deployment episodes behind the layer that a config must end at the exit to
#: enter the energy comparison: the paper compares energy at similar success, and a policy
#: that stands still until the time limit drains little without being efficient.
SIMILAR_SUCCESS = 0.9


def _layer_success_rates(data: Tables) -> dict[str, float]:
    """Each config's pooled success rate behind the layer, where deploy_runs.csv has the
    successes and episodes columns."""
    done: dict[str, list[float]] = {}
    for r in data.get("deploy_runs") or []:
        s, n = number(r.get("successes")), number(r.get("episodes"))
        if r.get("mode") == "layer" and not (math.isnan(s) or math.isnan(n)):
            acc = done.setdefault(r["config"], [0.0, 0.0])
            acc[0], acc[1] = acc[0] + s, acc[1] + n
    return {c: s / n for c, (s, n) in done.items() if n > 0}


def claim_eb4_most_efficient(data: Tables) -> tuple[str, str]:
    """Eb4 is the most energy-efficient policy in deployment (Sec. 5.3): behind the layer at
    the deployment settings, for every other config the probability that an eb4 seed uses less
    energy per episode than one of it, above 0.5. Only configs that end at least
    `SIMILAR_SUCCESS` of their episodes at the exit take part, so that the energy compared is
    about that of a success; the others are named apart."""
    seeds = _layer_seeds(data, "mean_energy_used")
    rates = _layer_success_rates(data)
    low = {c: rates[c] for c in seeds if rates.get(c, 1.0) < SIMILAR_SUCCESS}
    seeds = {c: v for c, v in seeds.items() if c not in low}
    if "eb4" not in seeds or len(seeds) < 2:
        return UNTESTED, (
            f"needs eb4 and another config deployed, each reaching the exit in at least "
            f"{SIMILAR_SUCCESS:.0%} of its episodes; have {sorted(seeds) or 'none'}"
        )
    verdicts, parts = [], []
    for c in config_order(seeds):
        if c == "eb4":
            continue
        pi = probability_of_improvement([-x for x in seeds["eb4"]], [-x for x in seeds[c]])
        v = verdict(pi, 0.5)
        verdicts.append(v)
        parts.append(f"P(eb4 uses less than {c}) {pi} ({v})")
    means = ", ".join(f"{c} {np.mean(seeds[c]):.2f}" for c in config_order(seeds))
    left_out = ""
    if low:
        rates_text = ", ".join(f"{c} {low[c]:.2f}" for c in config_order(low))
        left_out = (
            f"; left out, reaching the exit in under {SIMILAR_SUCCESS:.0%} of their episodes "
            f"behind the layer: {rates_text}"
        )
    return combine(verdicts), (
        f"energy per episode behind the layer [J], means over seeds: {means}; "
        + "; ".join(parts)
        + left_out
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
