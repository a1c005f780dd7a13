"""Learner throughput: full update steps per second on synthetic data.

One "step" is what the online learner does per environment step: sample a task batch and a
violation-enriched risk batch from NumPy replays, then Agent.update (SAC critics, actor,
alpha, safety critic, recovery policy). Prints nothing; services/ formats the result.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from learner.agent import Agent
from learner.config import AgentConfig
from learner.replay import RiskReplay, TaskReplay

_N_SYNTHETIC = 20_000  # replay fill; about the size of the reference's offline data
_VIOLATION_RATE = 0.034  # the paper's offline data: 1,363 violations in 40,000 tuples
_WARMUP_STEPS = 5  # first steps allocate optimiser state and warm caches: not timed


def bench_learner(
    device: str = "cpu", seconds: float = 10.0, batch_size: int = 256, hidden: int = 256
) -> dict[str, Any]:
    """Run full update steps for about `seconds` on `device` and report the rate.

    device: a torch device string, or "auto" for CUDA when available, else CPU.
    Raises RuntimeError for a CUDA device when torch has no CUDA.
    """
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    is_cuda = torch.device(device).type == "cuda"
    if is_cuda and not torch.cuda.is_available():
        raise RuntimeError(f"bench_learner: device {device!r} requested but CUDA is unavailable")

    cfg = AgentConfig(hidden=hidden, batch_size=batch_size, device=device)
    agent = Agent(cfg)
    task, risk = _synthetic_replays(cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)

    def step() -> float:
        t0 = time.perf_counter()
        tb, rb = task.sample(batch_size, rng), risk.sample(batch_size, rng)
        sample_s = time.perf_counter() - t0
        agent.update(tb, rb)  # returns host floats, so each step is synchronous on CUDA too
        return sample_s

    for _ in range(_WARMUP_STEPS):
        step()
    if is_cuda:
        torch.cuda.synchronize()

    n, sample_total = 0, 0.0
    start = time.perf_counter()
    while True:
        sample_total += step()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            break
    if is_cuda:
        torch.cuda.synchronize()
        elapsed = time.perf_counter() - start

    return {
        "device": str(agent.device),
        "device_name": torch.cuda.get_device_name(agent.device) if is_cuda else "cpu",
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "batch_size": batch_size,
        "hidden": hidden,
        "updates": n,
        "seconds": elapsed,
        "updates_per_s": n / elapsed,
        "ms_per_update": 1e3 * elapsed / n,
        "sample_ms_per_update": 1e3 * sample_total / n,
    }


def _synthetic_replays(cfg: AgentConfig, rng: np.random.Generator) -> tuple[TaskReplay, RiskReplay]:
    task = TaskReplay(cfg.obs_dim, cfg.act_dim, _N_SYNTHETIC)
    risk = RiskReplay(cfg.obs_dim, cfg.act_dim, _N_SYNTHETIC, cfg.violation_fraction)
    obs = rng.normal(size=(_N_SYNTHETIC, cfg.obs_dim)).astype(np.float32)
    next_obs = rng.normal(size=(_N_SYNTHETIC, cfg.obs_dim)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(_N_SYNTHETIC, cfg.act_dim)).astype(np.float32)
    cost = (rng.random(_N_SYNTHETIC) < _VIOLATION_RATE).astype(np.float32)
    reward = rng.normal(size=_N_SYNTHETIC).astype(np.float32)
    task.add_batch(
        {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "done": cost}
    )
    risk.add_batch({"obs": obs, "action": action, "cost": cost, "next_obs": next_obs, "done": cost})
    return task, risk
