"""Stable-Baselines3's SAC beside this project's plain SAC on ``PassiveMaze-v0``, in one run.

What a user would write instead of this project: SB3's `SAC` on the same env, with the same
network (two hidden layers of 256), batch (256), discount (0.9), learning rate, Polyak rate
and one update per env step after the warm-up. Both sides are timed the same way: env
steps/s while training (past the random warm-up), and updates/s of the update alone on a
filled replay. This project's side is `passive-rl train --learner sac` in this process
(``--no-ray``) and on Ray with one rollout actor. SB3 is an optional dependency
(``pip install -e ".[bench]"``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

_WARMUP = 1000  # random-action env steps before the first update, on both sides
_BATCH = 256
_HIDDEN = 256
_GAMMA = 0.9  # the paper's discount, TrainConfig's default
_MAX_STEPS = 200


def bench_sb3(seconds: float, config: str = "agnostic", precision: str = "auto") -> dict[str, Any]:
    """The rates of the module docstring, each measured for about `seconds`. RuntimeError
    when stable-baselines3 is not installed."""
    try:
        import stable_baselines3
    except ImportError as e:
        raise RuntimeError('bench sb3 needs stable-baselines3: pip install -e ".[bench]"') from e
    out: dict[str, Any] = {"sb3_version": stable_baselines3.__version__, "config": config}
    out.update(_sb3_rates(seconds, config))
    out.update(_own_rates(seconds, config, precision, out["sb3_updates_per_s"]))
    for key in ("no_ray", "ray"):
        out[f"ratio_{key}"] = out[f"own_{key}_env_steps_per_s"] / out["sb3_env_steps_per_s"]
    out["ratio_updates"] = out["own_updates_per_s"] / out["sb3_updates_per_s"]
    return out


def _sb3_rates(seconds: float, config: str) -> dict[str, float]:
    """SB3 SAC: env steps/s while training, and its update alone (``model.train``)."""
    from stable_baselines3 import SAC

    from maze.env import PassiveMazeEnv

    env = PassiveMazeEnv(config=config, max_steps=_MAX_STEPS, reward="progress")
    model = SAC(
        "MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=_WARMUP,
        batch_size=_BATCH, tau=0.005, gamma=_GAMMA, train_freq=1, gradient_steps=1,
        policy_kwargs={"net_arch": [_HIDDEN, _HIDDEN]}, device="cpu", seed=0, verbose=0,
    )  # fmt: skip
    model.learn(total_timesteps=_WARMUP + 50)  # random warm-up, then a few updates
    probe = time.perf_counter()
    model.learn(total_timesteps=50, reset_num_timesteps=False)
    per_step = (time.perf_counter() - probe) / 50
    steps = max(100, int(seconds / per_step))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    env_rate = steps / (time.perf_counter() - t0)
    updates = max(50, int(seconds / per_step))
    t0 = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=_BATCH)
    return {
        "sb3_env_steps_per_s": env_rate,
        "sb3_updates_per_s": updates / (time.perf_counter() - t0),
    }


def _own_rates(
    seconds: float, config: str, precision: str, sb3_updates_per_s: float
) -> dict[str, Any]:
    """This project's plain SAC: `train` in this process and on Ray (steady rates, as
    `bench.train` measures them), and its update alone."""
    import numpy as np

    from actors.agents import maze_agent_config
    from bench.learner import synthetic_replays
    from bench.train import TimedDriver, record_rate
    from learner import Agent
    from training.config import TrainConfig
    from training.driver import TRAIN_CHUNK
    from training.session import ray_session
    from training.trainer import train

    cfg = maze_agent_config(seed=0, use_recovery=False, precision=precision)
    agent = Agent(cfg)
    task, _ = synthetic_replays(cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    agent.train_on(task, None, 5, _BATCH, rng)
    n = max(50, int(seconds * sb3_updates_per_s))
    t0 = time.perf_counter()
    agent.train_on(task, None, n, _BATCH, rng)
    out: dict[str, Any] = {
        "own_updates_per_s": n / (time.perf_counter() - t0),
        "precision": agent.precision.to_dict(),
    }
    # Enough steps past the warm-up for about `seconds` at the update's rate, and for
    # several train chunks whatever `seconds` is (the steady rate runs from chunk to chunk).
    steps = _WARMUP + max(6 * TRAIN_CHUNK, int(seconds * out["own_updates_per_s"] * 0.6))
    with tempfile.TemporaryDirectory() as tmp:
        base = TrainConfig(
            config=config, learner="sac", warmup=_WARMUP, random_warmup=_WARMUP,
            pretrain_data="none", progress=False, rerun="none", max_steps=_MAX_STEPS,
            tensorboard=False, precision=precision, env_steps=steps,
        )  # fmt: skip
        for key, use_ray in (("no_ray", False), ("ray", True)):
            TimedDriver.reset()
            run_cfg = base.replace(ray=use_ray, out=str(Path(tmp) / key))
            if use_ray:
                with ray_session():
                    result = train(run_cfg, driver_cls=TimedDriver)
            else:
                result = train(run_cfg, driver_cls=TimedDriver)
            record_rate(out, f"own_{key}", "env_steps_per_s", result.wall_s, result.new_env_steps)
    return out


def print_bench_sb3(seconds: float, config: str = "agnostic", precision: str = "auto") -> dict:
    """`bench_sb3`, printed."""
    out = bench_sb3(seconds, config=config, precision=precision)
    print(
        f"bench sb3 [{config}, SAC, hidden {_HIDDEN}x2, batch {_BATCH}, gamma {_GAMMA}, one "
        f"update per env step; stable-baselines3 {out['sb3_version']}; this project's learner "
        f"in {out['precision']['precision']}]"
    )
    rows = [
        ("Stable-Baselines3 SAC", "sb3_env_steps_per_s", "sb3_updates_per_s", None),
        ("passive-rl sac, --no-ray", "own_no_ray_env_steps_per_s", "own_updates_per_s",
         "ratio_no_ray"),
        ("passive-rl sac, Ray, 1 actor", "own_ray_env_steps_per_s", None, "ratio_ray"),
    ]  # fmt: skip
    for what, steps, updates, ratio in rows:
        line = f"  {what:<30} {out[steps]:>8,.1f} env steps/s"
        if updates is not None:
            line += f"   update alone {out[updates]:>7,.1f}/s"
        if ratio is not None:
            line += f"   {out[ratio]:.2f}x SB3"
        print(line)
    print(f"  update alone: {out['ratio_updates']:.2f}x SB3's")
    return out
