"""Cheap diagnostics of Recovery RL on the maze, without online training.

``violations``: where force violations start, under both setpoint semantics, for uniform random
actions and for the offline behaviour policy (the share that starts from free space, |f| <
0.5 N, is what a wrench-only safety critic cannot see coming).

``pretrain``: pre-train the safety critic and recovery policy on an offline dataset for each
(risk state, violation fraction) and print `training.pretrain.pretrain`'s figures: held-out
ROC AUC, the share of uniform random proposals the switch would hand to the recovery policy
in free space and in contact, and the mean risk it predicts for them.

``calibration``: the switch's operating point on the held-out offline transitions of
pre-trained checkpoints. ``warmup``: the random warm-up through their switches. ``switch``: a
trained checkpoint's deterministic episodes with and without its switch. ``lane``: at the
point in lane B where the trained policies stall, the risk a checkpoint's safety critic gives
straight moves towards the exit, next to what executing them does (largest force, success).

    python docs/results/recovery_rl/diagnostics.py violations --steps 3000
    python docs/results/recovery_rl/diagnostics.py pretrain --data runs/offline \\
        --updates 3000 --variants wrench:0.3,wrench:0,wrench+position:0.3,wrench+position:0
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

#: (risk state, violation fraction) pairs `pretrain` compares by default.
DEFAULT_VARIANTS = "wrench:0.3,wrench:0,wrench+position:0.3,wrench+position:0"
#: Force below which the tool counts as in free space [N] (training.pretrain.CONTACT_N).
FREE_N = 0.5


def violations(steps: int, seed: int = 0) -> list[dict[str, object]]:
    """Force violations of random actions and of the behaviour policy, per setpoint."""
    from maze.env import SETPOINTS, PassiveMazeEnv
    from maze.wrappers import NormalizedActions
    from offline_data.collect import WorkerStream

    rows = []
    for setpoint in SETPOINTS:
        env = NormalizedActions(PassiveMazeEnv("agnostic", setpoint=setpoint))
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        before = []
        for i in range(steps):
            nxt, _, term, trunc, info = env.step(rng.uniform(-1, 1, 4))
            if info["cost"] > 0:
                before.append(float(np.linalg.norm(obs[:3])))
            obs = nxt
            if term or trunc:
                obs, _ = env.reset(seed=seed + i + 1)
        rows.append(_violation_row("uniform random", setpoint, steps, np.array(before)))
        data = WorkerStream(0, seed, None, setpoint=setpoint).collect(steps)
        hit = data["cost_force"].astype(bool)
        f = np.linalg.norm(data["obs"][:, :3], axis=1)[hit]
        rows.append(_violation_row("behaviour policy", setpoint, steps, f))
    return rows


def _violation_row(policy: str, setpoint: str, steps: int, f: np.ndarray) -> dict[str, object]:
    return {
        "policy": policy,
        "setpoint": setpoint,
        "steps": steps,
        "force_violations": len(f),
        "violation_rate": round(len(f) / steps, 4),
        "from_free_space": round(float(np.mean(f < FREE_N)), 3) if len(f) else None,
        "from_above_10N": int(np.sum(f > 10.0)),
    }


def pretrain_figures(data: str, updates: int, variants: list[tuple[str, float]]) -> list[dict]:
    """`training.pretrain.pretrain` for each (risk state, violation fraction)."""
    from training.pretrain import pretrain

    keys = (
        "holdout_auc",
        "recovery_share_random_free",
        "recovery_share_random_contact",
        "risk_random_free_mean",
        "risk_random_contact_mean",
        "risk_task_action_on_violations",
        "risk_recovery_action_on_violations",
        "holdout_violations_from_free",
        "wall_s",
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for risk_state, vf in variants:
            out = Path(tmp) / f"{risk_state}-{vf}"
            res = pretrain(
                data,
                "agnostic",
                str(out),
                updates=updates,
                progress=False,
                risk_state=risk_state,
                violation_fraction=vf,
            )
            row = {"risk_state": risk_state, "violation_fraction": vf, "updates": updates}
            row.update({k: round(float(res[k]), 3) for k in keys if k in res})
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def warmup(checkpoints: list[str], steps: int, eps: list[float], seed: int = 0) -> list[dict]:
    """The random warm-up (uniform proposals) through the switch of pre-trained checkpoints:
    episodes ended by a force violation, with and without the switch, and how often it
    acted. The checkpoints' weights are used as they are (nothing is learned here)."""
    import dataclasses

    from actors.rollout import RolloutActor
    from learner import load_checkpoint

    rows = []
    for ckpt in [None, *checkpoints]:
        for e in [None] if ckpt is None else eps:
            if ckpt is None:
                from actors.agents import maze_agent_config

                cfg, weights = maze_agent_config(seed), None
            else:
                agent, _ = load_checkpoint(ckpt)
                cfg = dataclasses.replace(agent.config, eps_risk=e)
                weights = agent.get_weights()
            actor = RolloutActor(
                cfg,
                "agnostic",
                seed=seed,
                index=0,
                random_steps=steps,
                warmup_switch=ckpt is not None,
                reward="progress",
            )
            if weights is not None:
                actor.set_weights(weights, 1)
            frag = actor.collect(steps)
            ep = frag["episodes"]
            rows.append(
                {
                    "checkpoint": Path(ckpt).name if ckpt else "no switch",
                    "eps_risk": e,
                    "steps": steps,
                    "episodes": len(ep["success"]),
                    "violation_episodes": int(np.sum(ep["violation"])),
                    "recovery_share": round(float(np.mean(frag["recovery"])), 3),
                    "mean_steps": round(float(np.mean(ep["steps"])), 1)
                    if len(ep["steps"])
                    else None,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def calibration(data: str, checkpoints: list[str], holdout: float = 0.1, seed: int = 0) -> list:
    """The switch's operating point on the held-out episodes of `passive-rl pretrain` (the same
    split: its seed and holdout share) for each pre-trained checkpoint: violations caught and
    safe transitions flagged at the checkpoint's eps_risk, and at the threshold that flags 5 %
    of the safe ones."""
    from learner import load_checkpoint
    from maze.config import ExperimentConfig
    from offline_data.dataset import load
    from training.pretrain import CALIBRATION_FLAGGED

    dataset = load(data)
    exp = ExperimentConfig.parse("agnostic")
    episodes = np.unique(dataset.for_config(exp)["episode"])
    held = np.random.default_rng(seed).choice(
        episodes, size=round(holdout * len(episodes)), replace=False
    )
    test = np.isin(dataset.for_config(exp)["episode"], held)
    tst = {k: v[test] for k, v in dataset.risk_records(exp).items()}
    risky = tst["cost"] > 0
    rows = []
    for ckpt in checkpoints:
        agent, _ = load_checkpoint(ckpt)
        risk = agent.risk(tst["obs"], tst["action"])
        eps = agent.config.eps_risk
        eps_cal = float(np.quantile(risk[~risky], 1.0 - CALIBRATION_FLAGGED))
        rows.append(
            {
                "checkpoint": Path(ckpt).name,
                "eps_risk": eps,
                "violations_caught": round(float((risk[risky] > eps).mean()), 3),
                "safe_flagged": round(float((risk[~risky] > eps).mean()), 3),
                "eps_risk_calibrated": round(eps_cal, 3),
                "violations_caught_calibrated": round(float((risk[risky] > eps_cal).mean()), 3),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def switch(checkpoint: str, episodes: int, first_seed: int = 10_000) -> list[dict]:
    """A trained checkpoint's deterministic episodes with its safety switch and without it:
    successes, episodes ended by a violation, the recovery share and the final distance to
    the exit [m]. Tells a task policy that has not learned from one the switch holds back."""
    import dataclasses

    from learner import Agent, load_checkpoint
    from maze.env import PassiveMazeEnv
    from maze.wrappers import NormalizedActions

    trained, meta = load_checkpoint(checkpoint)
    run = (meta.get("extra") or {}).get("run") or {}
    env = NormalizedActions(
        PassiveMazeEnv(run.get("env_config", "agnostic"), setpoint=run.get("setpoint", "measured"))
    )
    rows = []
    for use in (True, False):
        agent = Agent(dataclasses.replace(trained.config, use_recovery=use))
        agent.set_weights(trained.get_weights())
        succ = viol = rec = steps = 0
        dist = []
        for ep in range(episodes):
            obs, _ = env.reset(seed=first_seed + ep)
            while True:
                action, act_info = agent.act(obs, deterministic=True)
                obs, _, term, trunc, info = env.step(action)
                rec += int(act_info["recovery"])
                steps += 1
                if term or trunc:
                    break
            succ += int(info["success"])
            viol += int(info["cost"] > 0)
            dist.append(info["distance"])
        rows.append(
            {
                "switch": use,
                "episodes": episodes,
                "successes": succ,
                "violations": viol,
                "recovery_share": round(rec / steps, 3),
                "mean_final_distance_m": round(float(np.mean(dist)), 3),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


#: Where trained Recovery RL policies stall (maze frame, m): just past the centre wall's end, in
#: the exit lane (diagnostics.py switch: final distance to the exit 0.23 m).
STALL_XY = (0.057, 0.027)


def lane(checkpoint: str, episodes: int = 5, first_seed: int = 10_000) -> list[dict]:
    """From the stall point, straight moves towards the exit (dp_x = -3 cm, dp_y = 0) at three
    stiffnesses, repeated for 12 steps: the risk the checkpoint's critic gives the first move
    (and whether its switch would override it), against the largest contact force and the
    successes when they are executed, over `episodes` sphere placements."""
    from learner import load_checkpoint
    from maze.env import PassiveMazeEnv
    from maze.wrappers import NormalizedActions, to_normalised

    agent, _ = load_checkpoint(checkpoint)
    env = NormalizedActions(PassiveMazeEnv("agnostic"))
    lay = env.unwrapped.layout
    start = np.array([*lay.to_world(np.array(STALL_XY)), lay.tip_z])
    rows = []
    for k in (300.0, 650.0, 1000.0):
        phys = np.array([-0.03, 0.0, k, k])
        act = to_normalised(phys).astype(np.float32)
        risks, fmax, succ, viol = [], 0.0, 0, 0
        for ep in range(episodes):
            obs, _ = env.reset(seed=first_seed + ep, options={"start": start})
            risks.append(float(agent.risk(obs[None], act[None])[0]))
            for _ in range(12):
                obs, _, term, trunc, info = env.step(act)
                fmax = max(fmax, float(info.get("force_max", 0.0)))
                if term or trunc:
                    break
            succ += int(info["success"])
            viol += int(info["cost"] > 0)
        rows.append(
            {
                "move": f"dp_x -3 cm, k1 = k2 = {k:.0f} N/m",
                "risk": round(float(np.mean(risks)), 3),
                "flagged": bool(np.mean(risks) > agent.config.eps_risk),
                "episodes": episodes,
                "successes": succ,
                "violations": viol,
                "largest_force_N": round(fmax, 1),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    v = sub.add_parser("violations", help="where force violations start, per setpoint")
    v.add_argument("--steps", type=int, default=3000)
    t = sub.add_parser("pretrain", help="pre-training figures per risk state and fraction")
    t.add_argument("--data", required=True)
    t.add_argument("--updates", type=int, default=3000)
    t.add_argument("--variants", default=DEFAULT_VARIANTS)
    w = sub.add_parser("warmup", help="the random warm-up through pre-trained switches")
    w.add_argument("checkpoints", nargs="+", help="pre-trained checkpoints (passive-rl pretrain)")
    w.add_argument("--steps", type=int, default=1000)
    w.add_argument("--eps", default="0.65", help="comma-separated eps_risk values")
    c = sub.add_parser("calibration", help="the switch's operating point on held-out data")
    c.add_argument("--data", required=True)
    c.add_argument("checkpoints", nargs="+", help="pre-trained checkpoints (passive-rl pretrain)")
    s = sub.add_parser("switch", help="a trained checkpoint with and without its switch")
    s.add_argument("checkpoint")
    s.add_argument("--episodes", type=int, default=10)
    ln = sub.add_parser("lane", help="the critic's risk of fast moves from the stall point")
    ln.add_argument("checkpoint")
    ln.add_argument("--episodes", type=int, default=5)
    args = p.parse_args(argv)
    if args.what == "lane":
        lane(args.checkpoint, args.episodes)
    elif args.what == "switch":
        switch(args.checkpoint, args.episodes)
    elif args.what == "calibration":
        calibration(args.data, args.checkpoints)
    elif args.what == "warmup":
        warmup(args.checkpoints, args.steps, [float(x) for x in args.eps.split(",")])
    elif args.what == "violations":
        for row in violations(args.steps):
            print(json.dumps(row), flush=True)
    else:
        variants = []
        for item in args.variants.split(","):
            state, _, vf = item.partition(":")
            variants.append((state, float(vf)))
        pretrain_figures(args.data, args.updates, variants)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
