"""Learner throughput against the matmul-bound limit, on synthetic data.

One "update" is what the online learner does per environment step: sample a task batch and a
violation-enriched risk batch from NumPy replays, then a full update (SAC critics, actor,
alpha, safety critic, recovery policy). The limit is the rate at which the device runs just
the update's matrix products: every layer's forward product and the backward products the
update needs (weight and input gradients of trained passes, input gradients through the
critics the policies are trained against), each timed as a plain 2-D matmul of its exact
shape and layout, on the same device and torch threads.

The machine may be shared, so every figure is the best of several interleaved rounds: the
least disturbed round is the closest to the true cost, and interleaving exposes the update
and the limit to the same load. A profiled chunk of updates then gives the share of the
update's time spent in matrix products; the ratio over that share is how fast the products run
inside the update against the same products timed alone (1.0 when nothing evicts their
operands from the cache). For a bf16 update, the fp32 update of the same rounds gives the
bf16 ceiling (`bf16_ceiling`): how near the bf16 limit an update can come whose work beside
the products stays in fp32. Prints nothing; services/ formats the result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from learner.agent import Agent
from learner.config import AgentConfig
from learner.multi import MultiSeedAgent
from learner.replay import RiskReplay, TaskReplay

_N_SYNTHETIC = 20_000  # replay fill; about the size of the reference's offline data
_VIOLATION_RATE = 0.034  # the paper's offline data: 1,363 violations in 40,000 tuples
_WARMUP_STEPS = 5  # first steps allocate optimiser state and warm caches: not timed
_ROUNDS = 5  # interleaved rounds of (limit, updates); the best of each is reported
# Length of one timed chunk of updates inside a round. Short on CPU, where a chunk of even
# one update has no device round trip, so that a machine shared with periodic work still
# yields undisturbed chunks; longer on CUDA, where each chunk ends with one metrics read.
_CHUNK_S = {"cpu": 0.02, "cuda": 0.05}
_PROFILED_STEPS = 10  # updates under the profiler for the matrix products' share
# The profiler's names of the matrix products (plain, batched, with a fused bias add).
_GEMM_OPS = frozenset({"aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm"})

# A GEMM of the update: (m, k, n, how), how = "fwd" W @ X, "wgrad" dY @ X^T, "dgrad" W^T @ dY.
Gemm = tuple[int, int, int, str]


def update_gemms(cfg: AgentConfig, batch_size: int) -> Counter[Gemm]:
    """Every matrix product of one full update, counted per network member.

    Networks are feature-major (activations (features, batch)), as the update runs them.
    """
    a, h, b = cfg.act_dim, cfg.hidden, batch_size
    task_dim, risk_dim = len(cfg.task_obs_idx), len(cfg.risk_obs_idx)
    policy_task = [(h, task_dim), (h, h), (2 * a, h)]  # (out, in) per layer
    policy_risk = [(h, risk_dim), (h, h), (2 * a, h)]
    critic = [(h, task_dim + a), (h, h), (1, h)]
    safety = [(h, risk_dim + a), (h, h), (1, h)]
    out: Counter[Gemm] = Counter()

    def forward(layers: list[tuple[int, int]], n: int) -> None:
        for o, i in layers:
            out[(o, i, b, "fwd")] += n

    def trained(layers: list[tuple[int, int]], n: int) -> None:
        # Weight gradients everywhere; input gradients except into the data-fed first layer.
        forward(layers, n)
        for j, (o, i) in enumerate(layers):
            out[(o, b, i, "wgrad")] += n
            if j > 0:
                out[(i, o, b, "dgrad")] += n

    def through(layers: list[tuple[int, int]], n: int) -> None:
        # Frozen weights, gradient to the input (the action) only.
        forward(layers, n)
        for o, i in layers:
            out[(i, o, b, "dgrad")] += n

    # SAC: target policy, twin targets, twin critics, policy through the twin critics.
    forward(policy_task, 1)
    forward(critic, 2)
    trained(critic, 2)
    trained(policy_task, 1)
    through(critic, 2)
    # Safety: target policy, twin target heads, twin heads, recovery through the twin heads.
    forward(policy_task, 1)
    forward(safety, 2)
    trained(safety, 2)
    trained(policy_risk, 1)
    through(safety, 2)
    return out


def update_flops(cfg: AgentConfig, batch_size: int) -> int:
    """Floating-point operations (2 per multiply-add) of one update's matrix products."""
    return sum(2 * m * k * n * c for (m, k, n, _), c in update_gemms(cfg, batch_size).items())


def is_hidden_gemm(gemm: Gemm, hidden: int) -> bool:
    """Whether a product of `update_gemms` is one of a hidden-to-hidden layer's three (its
    forward product, input gradient and weight gradient): those that run in bf16 under
    ``precision="bf16"`` (`learner.precision`)."""
    m, k, n, how = gemm
    if how == "wgrad":  # dY (out, batch) @ X^T (batch, in)
        return m == hidden and n == hidden
    return m == hidden and k == hidden  # fwd W (out, in) @ X, dgrad W^T (in, out) @ dY


def matmul_seconds(
    cfg: AgentConfig,
    batch_size: int,
    device: torch.device,
    reps: int = 5,
    rounds: int = 3,
    precision: str = "fp32",
) -> float:
    """Best-case time of one update's matrix products: each distinct GEMM timed alone as a
    2-D matmul of its exact shape and operand layout, best of `rounds`, times its count; in
    `precision` ("fp32", or "bf16": the hidden layers' products on bf16 operands, as the
    bf16 update runs them)."""
    is_cuda = device.type == "cuda"
    total = 0.0
    for gemm, count in update_gemms(cfg, batch_size).items():
        low = precision == "bf16" and is_hidden_gemm(gemm, cfg.hidden)
        fn = _gemm(*gemm, device, torch.bfloat16 if low else torch.float32)
        for _ in range(2):
            fn()
        best = float("inf")
        for _ in range(rounds):
            if is_cuda:
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            if is_cuda:
                torch.cuda.synchronize(device)
            best = min(best, (time.perf_counter() - t0) / reps)
        total += best * count
    return total


def _gemm(
    m: int, k: int, n: int, how: str, device: torch.device, dtype: torch.dtype = torch.float32
) -> Callable[[], Any]:
    """A matmul (m, k) @ (k, n) with the operand layouts the update's product of `how` has."""
    gen = torch.Generator().manual_seed(0)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen).to(device, dtype)

    if how == "fwd":  # W (out, in) @ X (in, batch)
        lhs, rhs = rand(m, k), rand(k, n)
    elif how == "wgrad":  # dY (out, batch) @ X^T, X stored (in, batch)
        lhs, rhs = rand(m, k), rand(n, k).t()
    else:  # dgrad: W^T, W stored (out, in), @ dY (out, batch)
        lhs, rhs = rand(k, m).t(), rand(k, n)
    return lambda: torch.mm(lhs, rhs)


def bench_learner(
    device: str = "cpu",
    seconds: float = 10.0,
    batch_size: int = 256,
    hidden: int = 256,
    compile: bool = False,
    precision: str = "fp32",
) -> dict[str, Any]:
    """Full updates for about `seconds` on `device`: the rate, the matmul-bound limits
    measured in the same run (fp32's and bf16's), and the ratios.

    device: a torch device string, or "auto" for CUDA when available, else CPU.
    compile: run the update through torch.compile (StackedLearner.compile); the
    compilation happens in the untimed warm-up.
    precision: the update's (`learner.precision`: fp32, bf16 or auto). When it resolves to
    bf16, an fp32 agent's updates run in the same rounds, for the speed-up.
    Raises RuntimeError for a CUDA device when torch has no CUDA.
    """
    dev = _resolve(device, "bench_learner")
    base = AgentConfig(hidden=hidden, batch_size=batch_size, device=str(dev))
    task, risk = synthetic_replays(base, np.random.default_rng(0))

    def arm(p: str) -> _Arm:
        agent = Agent(dataclasses.replace(base, precision=p))
        if compile:
            agent._stack.compile()
        rng = np.random.default_rng(1)
        return _Arm(
            agent._stack,
            lambda n: agent.train_on(task, risk, n, batch_size, rng),
            lambda: (task.sample_rows(batch_size, rng), risk.sample_rows(batch_size, rng)),
        )

    out = _measure_arms(arm, precision, base, seconds)
    out.update(_describe(dev, base), compiled=compile)
    out["updates"] = out.pop("steps")
    out["updates_per_s"] = out.pop("steps_per_s")
    out["best_updates_per_s"] = out.pop("best_steps_per_s")
    out["ms_per_update"] = 1e3 / out["updates_per_s"]
    # One update's samples from both replays, timed alone (the timed updates include them).
    out["sample_ms_per_update"] = out.pop("sample_ms_per_step")
    return out


def bench_multi_learner(
    seeds: int = 5,
    device: str = "cpu",
    seconds: float = 10.0,
    batch_size: int = 256,
    hidden: int = 256,
    compile: bool = False,
    precision: str = "fp32",
) -> dict[str, Any]:
    """`seeds` agents trained at once by a MultiSeedAgent: seed-updates/s (one seed's full
    update counts one), against the single agent's matmul-bound limits of the same run.
    Arguments as bench_learner."""
    dev = _resolve(device, "bench_multi_learner")
    if seeds < 1:
        raise ValueError(f"seeds={seeds} must be >= 1")
    base = AgentConfig(hidden=hidden, batch_size=batch_size, device=str(dev))
    replays = [synthetic_replays(base, np.random.default_rng(s)) for s in range(seeds)]
    tasks, risks = [r[0] for r in replays], [r[1] for r in replays]

    def arm(p: str) -> _Arm:
        cfg = dataclasses.replace(base, precision=p)
        group = MultiSeedAgent([dataclasses.replace(cfg, seed=s) for s in range(seeds)])
        if compile:
            group._stack.compile()
        rngs = [np.random.default_rng(100 + s) for s in range(seeds)]

        def sample() -> None:
            for t, r, g in zip(tasks, risks, rngs, strict=True):
                t.sample_rows(batch_size, g)
                r.sample_rows(batch_size, g)

        return _Arm(
            group._stack, lambda n: group.train_on(tasks, risks, n, batch_size, rngs), sample
        )

    out = _measure_arms(arm, precision, base, seconds, seeds=seeds)
    out.update(_describe(dev, base), compiled=compile)
    out["seeds"] = seeds
    out["group_updates"] = out.pop("steps")
    out["group_updates_per_s"] = out.pop("steps_per_s")
    out["seed_updates_per_s"] = seeds * out["group_updates_per_s"]
    out["best_seed_updates_per_s"] = seeds * out.pop("best_steps_per_s")
    out["sample_ms_per_group_update"] = out.pop("sample_ms_per_step")
    return out


@dataclasses.dataclass
class _Arm:
    """One learner under measurement: its engine, `train(n)` and one update's sampling."""

    stack: Any
    train: Callable[[int], Any]
    sample: Callable[[], Any]
    best_step: float = float("inf")
    steps: int = 0
    elapsed: float = 0.0
    chunk: int = 1


def _measure_arms(
    make: Callable[[str], _Arm],
    precision: str,
    cfg: AgentConfig,
    seconds: float,
    seeds: int = 1,
) -> dict[str, Any]:
    """Interleaved rounds of (the fp32 and bf16 matmul limits, chunks of updates of the
    measured learner and, when it runs in bf16, of an fp32 one); best and overall figures.

    Every ratio is per seed against the single agent's limit: ``ratio_to_limit`` against the
    limit of the update's own precision, ``ratio_to_fp32_limit`` against fp32's."""
    main = make(precision)
    choice = main.stack.precision
    arms = {"main": main}
    if choice.precision == "bf16":
        arms["fp32"] = make("fp32")
    dev = main.stack.device
    is_cuda = dev.type == "cuda"

    def sync() -> None:
        if is_cuda:
            torch.cuda.synchronize(dev)

    chunk_s = _CHUNK_S.get(dev.type, 0.05)
    for a in arms.values():
        a.train(_WARMUP_STEPS)
        sync()
        # Chunk length in updates, from a first timed chunk.
        t0 = time.perf_counter()
        a.train(2)
        sync()
        a.chunk = max(1, int(chunk_s / max((time.perf_counter() - t0) / 2, 1e-6)))

    best_gemm = {"fp32": float("inf"), "bf16": float("inf")}
    per_round = seconds / _ROUNDS
    for _ in range(_ROUNDS):
        for p in best_gemm:
            best_gemm[p] = min(best_gemm[p], matmul_seconds(cfg, cfg.batch_size, dev, precision=p))
        for a in arms.values():
            round_start = time.perf_counter()
            while True:
                t0 = time.perf_counter()
                a.train(a.chunk)  # reads the metrics back once: on CUDA that waits for the chunk
                sync()
                t1 = time.perf_counter()
                a.best_step = min(a.best_step, (t1 - t0) / a.chunk)
                a.steps += a.chunk
                if t1 - round_start >= per_round:
                    a.elapsed += t1 - round_start
                    break

    n_sample = 50
    t0 = time.perf_counter()
    for _ in range(n_sample):
        main.sample()
    sample_s = (time.perf_counter() - t0) / n_sample

    limits = {p: 1.0 / t for p, t in best_gemm.items()}
    own = limits[choice.precision]
    best_rate = seeds / main.best_step
    share = gemm_time_share(main.train, _PROFILED_STEPS, cuda=is_cuda)
    flops = update_flops(cfg, cfg.batch_size)
    out = {
        "precision": choice.to_dict(),
        "steps": main.steps,
        "seconds": main.elapsed,
        "steps_per_s": main.steps / main.elapsed,
        "best_steps_per_s": 1.0 / main.best_step,
        "sample_ms_per_step": 1e3 * sample_s,
        "matmul_gflop_per_update": flops / 1e9,
        "matmul_ms_per_update": 1e3 / own,
        "matmul_gflop_per_s": flops * own / 1e9,
        "limit_updates_per_s": own,
        "limit_fp32_updates_per_s": limits["fp32"],
        "limit_bf16_updates_per_s": limits["bf16"],
        # Rate over limit, both from their least disturbed rounds; per seed for a group.
        "ratio_to_limit": best_rate / own,
        "ratio_to_fp32_limit": best_rate / limits["fp32"],
        "ratio_to_bf16_limit": best_rate / limits["bf16"],
        # The same from the overall rate, which also carries whatever load the machine had.
        "ratio_to_limit_overall": seeds * main.steps / main.elapsed / own,
        "gemm_share": share,
        # Speed of the products inside the update against the same products timed alone.
        "gemm_efficiency": best_rate / own / share if share > 0 else float("nan"),
    }
    if "fp32" in arms:
        fp32 = arms["fp32"]
        out["fp32_best_steps_per_s"] = 1.0 / fp32.best_step
        out["speedup_over_fp32"] = fp32.best_step / main.best_step
        fp32_share = gemm_time_share(fp32.train, _PROFILED_STEPS, cuda=is_cuda)
        out["fp32_gemm_share"] = fp32_share
        out.update(bf16_ceiling(fp32.best_step / seeds, fp32_share, 1.0 / limits["bf16"]))
    return out


def bf16_ceiling(fp32_step_s: float, fp32_gemm_share: float, bf16_gemm_s: float) -> dict:
    """How close to the bf16 limit a bf16 update can come while the work beside its products
    stays in fp32, as `learner.precision` keeps it (Adam, losses, activations, biases).

    fp32_step_s: one seed's fp32 update; fp32_gemm_share: the products' share of it (the
    profiler's); bf16_gemm_s: one seed's products at the bf16 limit. The rest of the fp32
    update, ``fp32_step_s * (1 - share)``, is the part bf16 does not speed up; with the
    products at the bf16 limit on top of it, the update reaches
    ``bf16_gemm_s / (bf16_gemm_s + rest)`` of that limit, and no more: the casts a bf16
    update adds only lower it.
    """
    if not 0.0 <= fp32_gemm_share <= 1.0:
        raise ValueError(f"fp32_gemm_share={fp32_gemm_share} must be in [0, 1]")
    if fp32_step_s <= 0 or bf16_gemm_s <= 0:
        raise ValueError(f"fp32_step_s={fp32_step_s} and bf16_gemm_s={bf16_gemm_s} must be > 0")
    rest = fp32_step_s * (1.0 - fp32_gemm_share)
    return {
        "fp32_rest_ms_per_update": 1e3 * rest,
        "bf16_ceiling_ratio": bf16_gemm_s / (bf16_gemm_s + rest),
    }


def gemm_time_share(train: Callable[[int], Any], steps: int, cuda: bool = False) -> float:
    """Share of the self time of `train(steps)` spent in matrix products, from torch's
    profiler (device time on CUDA, CPU time otherwise); 0.0 when nothing was recorded."""
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with _quiet_stderr(), profile(activities=activities) as prof:
        train(steps)
        if cuda:
            torch.cuda.synchronize()
    events = prof.key_averages()

    def self_time(e: Any) -> float:
        return float(e.self_device_time_total if cuda else e.self_cpu_time_total)

    total = sum(self_time(e) for e in events)
    gemm = sum(self_time(e) for e in events if e.key in _GEMM_OPS)
    return gemm / total if total > 0 else 0.0


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Silence file descriptor 2: the profiler's native side logs a line on every start and
    stop there, past Python's sys.stderr."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _resolve(device: str, who: str) -> torch.device:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"{who}: device {device!r} requested but CUDA is unavailable")
    return dev


def _describe(dev: torch.device, cfg: AgentConfig) -> dict[str, Any]:
    is_cuda = dev.type == "cuda"
    return {
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if is_cuda else "cpu",
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "batch_size": cfg.batch_size,
        "hidden": cfg.hidden,
    }


def synthetic_replays(cfg: AgentConfig, rng: np.random.Generator) -> tuple[TaskReplay, RiskReplay]:
    """A task and a risk replay of random transitions for `cfg`'s shapes (the benchmarks' and
    the learner tests' data: the update's cost does not depend on what the numbers are)."""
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


# An update's allocation pattern in small: four 5 MB tensors (a 10-seed group's twin-critic
# activation) alive at once and freed, 50 rounds after 5 warm-up rounds; prints the rounds'
# minor page faults.
_FAULT_PROBE = """
import resource, sys
import torch
from learner.memory import keep_freed_memory
keep_freed_memory()
def one_round():
    alive = []
    for _ in range(4):
        t = torch.empty(20, 256, 256)
        t.fill_(1.0)
        alive.append(t)
    del alive
for _ in range(5):
    one_round()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    one_round()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def freed_memory_page_faults(repeats: int = 3) -> dict[str, float]:
    """Page faults per round of update-sized tensors, with `learner.memory`'s setting and with
    glibc's defaults (`PASSIVE_RL_KEEP_FREED_MEMORY=0`), each in fresh interpreters, the two
    alternated; median of `repeats`. glibc's dynamic thresholds make the second figure depend
    on the interpreter's heap, which is why this is measured rather than asserted."""
    import statistics
    import subprocess

    from learner.memory import SWITCH

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    faults: dict[str, list[int]] = {"on": [], "off": []}
    for _ in range(repeats):
        for mode in faults:
            run_env = {**env, SWITCH: "1" if mode == "on" else "0"}
            out = subprocess.run(
                [sys.executable, "-c", _FAULT_PROBE],
                capture_output=True,
                text=True,
                check=True,
                env=run_env,
                timeout=300,
            )
            faults[mode].append(int(out.stdout.strip().splitlines()[-1]))
    tensor_pages = 20 * 256 * 256 * 4 // 4096
    return {f"faults_per_round_{mode}": statistics.median(v) / 50 for mode, v in faults.items()} | {
        "tensor_pages": tensor_pages
    }


def print_bench_learner(seconds: float, precision: str = "auto") -> dict[str, dict]:
    """The learner against its matmul-bound limits, one agent and groups of 5 and 10 seeds, on
    CPU and (when present) CUDA, in `precision` (beside fp32 when that is bf16); then
    offline collection per actor."""
    from bench.sim import rate_of
    from learner import memory
    from offline_data.collect import WorkerStream

    out: dict[str, dict] = {}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        res = bench_learner(device=dev, seconds=seconds, precision=precision)
        out[f"{dev}/single"] = res
        choice = res["precision"]
        print(
            f"bench learner [{dev}: {res['device_name']}, torch {res['torch_version']}, "
            f"{res['torch_threads']} threads, batch {res['batch_size']}, "
            f"hidden {res['hidden']}; best of interleaved rounds]"
        )
        print(f"  precision               {_precision_line(choice)}")
        for p in ("fp32", "bf16"):
            limit = res[f"limit_{p}_updates_per_s"]
            print(
                f"  matmul-bound limit {p}  {limit:>8,.1f} updates/s   "
                f"({res['matmul_gflop_per_update']:.2f} GFLOP/update at "
                f"{res['matmul_gflop_per_update'] * limit:,.0f} GFLOP/s"
                f"{'; hidden layers in bf16' if p == 'bf16' else ''})"
            )
        print(
            f"  single agent            {res['best_updates_per_s']:>8,.1f} updates/s   "
            f"ratio {res['ratio_to_limit']:.2f}   ({choice['precision']}; overall "
            f"{res['updates_per_s']:,.1f}/s, ratio {res['ratio_to_limit_overall']:.2f}; "
            f"sampling {res['sample_ms_per_update']:.3f} ms/update)"
        )
        print(_ratios_line(res, 1))
        print(_gemm_line(res))
        for seeds in (5, 10):
            m = bench_multi_learner(seeds=seeds, device=dev, seconds=seconds, precision=precision)
            out[f"{dev}/seeds{seeds}"] = m
            print(
                f"  {seeds:>2} seeds at once       {m['best_seed_updates_per_s']:>8,.1f} "
                f"seed-updates/s   ratio {m['ratio_to_limit']:.2f}   (overall "
                f"{m['seed_updates_per_s']:,.1f}/s, ratio {m['ratio_to_limit_overall']:.2f}; "
                f"limit this run {m['limit_updates_per_s']:,.1f}/s)"
            )
            print(_ratios_line(m, seeds))
            print(_gemm_line(m))
    pf = freed_memory_page_faults()
    print(
        f"bench freed-memory setting: {pf['faults_per_round_on']:,.0f} page faults per round of "
        f"four {pf['tensor_pages']}-page tensors with it, {pf['faults_per_round_off']:,.0f} "
        f"with glibc's defaults ({memory.SWITCH}=0)"
    )
    out["cpu/freed_memory"] = pf
    # Offline collection per actor: one collector's stream, in this process (what each Ray
    # collector actor runs).
    stream = WorkerStream(0, seed=0)
    rate = rate_of(lambda: stream.collect(50), seconds, 50)
    print(f"bench offline collection: {rate:,.1f} transitions/s per actor (behaviour policy)")
    return out


def _precision_line(choice: dict[str, Any]) -> str:
    line = f"{choice['precision']} (asked {choice['requested']}; bf16 units: "
    line += choice["bf16_hardware"]
    if choice.get("probe_speedup") is not None:
        line += f"; start-up probe: bf16 {choice['probe_speedup']:.2f}x fp32"
    return line + ")"


def _ratios_line(res: dict, seeds: int) -> str:
    """The rate against both limits and, for a bf16 update, the fp32 update of this run."""
    line = (
        f"{'':28}ratio to the fp32 limit {res['ratio_to_fp32_limit']:.2f}, "
        f"to the bf16 limit {res['ratio_to_bf16_limit']:.2f}"
    )
    if "speedup_over_fp32" in res:
        line += (
            f"; {res['speedup_over_fp32']:.2f}x the fp32 update of this run "
            f"({seeds * res['fp32_best_steps_per_s']:,.1f}/s)"
        )
    if "bf16_ceiling_ratio" in res:
        line += (
            f"\n{'':28}bf16 ceiling {res['bf16_ceiling_ratio']:.2f} of the bf16 limit "
            f"(products at the limit, the other {res['fp32_rest_ms_per_update']:.2f} ms of "
            f"the fp32 update unchanged; its products {res['fp32_gemm_share']:.0%} of it)"
        )
    return line


def _gemm_line(res: dict) -> str:
    """The matrix products' share of an update and their speed there against alone."""
    return (
        f"{'':28}matrix products {res['gemm_share']:.0%} of the update, at "
        f"{res['gemm_efficiency']:.2f} of their speed alone"
    )
