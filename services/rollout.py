"""``passive-rl rollout``: scripted episodes of a task (the maze's wall follower, the peg's
spiral search and insertion) or random ones, with energy use."""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rollout", help="run a task's scripted policy (or random actions)")
    p.add_argument(
        "--task",
        default="maze",
        choices=["maze", "peg-in-hole"],
        help="maze (the wall follower) or peg-in-hole (spiral search and insertion); default: maze",
    )
    p.add_argument(
        "--config",
        default="eb6-ef5",
        help="experiment: agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive ad<B>, "
        "ad<B>-ef<F> (default: eb6-ef5)",
    )
    p.add_argument(
        "--tank-mode",
        default="filter",
        choices=["off", "monitor", "filter"],
        help="tank mode (default: filter, the passivity layer)",
    )
    p.add_argument("--episodes", type=int, default=3, help="number of episodes (default: 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument(
        "--policy",
        default="scripted",
        choices=["scripted", "random"],
        help="the task's scripted policy or uniformly random actions",
    )
    p.add_argument("--max-steps", type=int, default=300, help="time limit in env steps")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import maze  # noqa: F401  (registers the envs)
    from maze.tasks import task

    if args.episodes < 1:
        raise ValueError(f"--episodes={args.episodes} must be >= 1")
    spec = task(args.task)
    env = gym.make(
        spec.env_id, config=args.config, tank_mode=args.tank_mode, max_steps=args.max_steps
    )
    base = env.unwrapped
    policy = spec.scripted(base)
    env.action_space.seed(args.seed)
    rule = base.config.adaptive
    adaptive = (
        ""
        if rule is None
        else f"  (outer tank; adaptive: level {rule.level_free:g} J, flow limit "
        f"{rule.edot_free:g} W in free space)"
    )
    print(
        f"{spec.env_id}  config={base.config.name}  tank_mode={base.tank_mode.value}  "
        f"E_up={base.config.tank.e_up} J  Edot_low={base.config.tank.edot_low} W{adaptive}  "
        f"policy={args.policy}  {base.ticks_per_step} ticks/step"
    )
    header = (
        f"{'ep':>3} {'steps':>5} {'time s':>6} {'success':>7} {'E used J':>8} "
        f"{'E end J':>7} {'flow min W':>10} {'F max N':>7} {'violations':<18} {'wall s':>6}"
    )
    print(header)
    successes = 0
    for ep in range(args.episodes):
        t0 = time.perf_counter()
        obs, info = env.reset(seed=args.seed + ep)
        if hasattr(policy, "reset"):
            policy.reset()
        flow_min, f_max, used = np.inf, 0.0, 0.0
        # Energy left of the (outer) budget: the tank, plus an adaptive tank's reserve.
        e_left = float(info["tank_energy"])
        viol = {"force": False, "tank": False, "flow": False}
        steps = 0
        while True:
            action = policy(obs) if args.policy == "scripted" else env.action_space.sample()
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            used += max(e_left - info["tank_energy"], 0.0)
            e_left = float(info["tank_energy"])
            flow_min = min(flow_min, info["tank_flow_min"])
            f_max = max(f_max, info["force_max"])
            viol = {k: viol[k] or bool(v) for k, v in info["violations"].items()}
            if terminated or truncated:
                break
        successes += info["success"]
        vtxt = ",".join(k for k, v in viol.items() if v) or "none"
        print(
            f"{ep:>3} {steps:>5} {steps * base.ticks_per_step * base.dt:>6.1f} "
            f"{info['success']!s:>7} {used:>8.3f} {info['tank_energy']:>7.3f} "
            f"{flow_min:>10.3f} {f_max:>7.1f} {vtxt:<18} {time.perf_counter() - t0:>6.1f}"
        )
    print(f"success {successes}/{args.episodes}")
    env.close()
    return 0
