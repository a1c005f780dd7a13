"""The precision of the learner's matrix products: fp32, or bf16 where the hardware is fast.

In ``bf16`` the update runs the products of the hidden layers (the forward product of the
hidden-to-hidden layer, its input gradient and its weight gradient: almost all of an
update's arithmetic at the default sizes) on bfloat16 operands. The products accumulate in
fp32 inside the kernel (oneDNN on CPU, cuBLAS on CUDA) and their results are rounded once to
bfloat16; everything else stays fp32: the master weights, Adam's moments, the losses and
targets, the first layer (whose inner size is the observation's 10 to 20 entries, where
bf16 runs no faster and would round the inputs), the output layer and the input gradients
that carry the critics' action gradients to the policies. Acting and checkpoints are fp32 in
either mode, so a checkpoint trained in one mode loads and resumes in the other.

``auto`` picks bf16 where the device has bf16 units (AVX-512 BF16 or AMX on x86, bf16
tensor cores on CUDA) and a hidden-layer product measured at start-up runs at least
`AUTO_MIN_SPEEDUP` times faster in bf16 than in fp32; fp32 otherwise, so a machine without
fast bf16 runs as before. The measured figures go into the run's metadata, and the
learner actor records the resolved precision in its checkpoints' config, so that a resumed run
keeps it.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Literal, get_args

if TYPE_CHECKING:  # torch is imported where it runs: the config module imports this one
    import torch

Precision = Literal["fp32", "bf16", "auto"]
PRECISIONS: tuple[str, ...] = get_args(Precision)

#: bf16 must beat fp32 by this factor on the probe product for `auto` to pick it: a wide
#: margin, so that timing noise on a loaded machine does not flip the choice.
AUTO_MIN_SPEEDUP = 1.25

_CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


@dataclass(frozen=True)
class PrecisionChoice:
    """What a requested precision resolved to on a device, and why."""

    requested: str
    """The precision asked for: fp32, bf16 or auto."""
    precision: str
    """What the update runs: fp32 or bf16."""
    device: str
    """The torch device it was resolved for."""
    bf16_hardware: str
    """The device's bf16 support: the CPU flags found, a CUDA capability, or "none"."""
    probe_speedup: float | None
    """bf16 over fp32 speed of the probe product (hidden x hidden @ hidden x batch); None
    when nothing was measured (an explicit fp32 or bf16, or no bf16 hardware)."""

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def low_dtype(precision: str) -> torch.dtype | None:
    """The dtype of the hidden-layer products' operands: None for fp32 (no cast)."""
    import torch

    check_precision(precision, resolved=True)
    return torch.bfloat16 if precision == "bf16" else None


def check_precision(value: object, resolved: bool = False) -> str:
    """`value` if it names a precision (fp32 or bf16 only when `resolved`), else ValueError."""
    allowed = ("fp32", "bf16") if resolved else PRECISIONS
    if value not in allowed:
        raise ValueError(f"precision={value!r} is invalid; expected one of {list(allowed)}")
    return str(value)


def bf16_hardware(device: torch.device | str) -> str:
    """The device's bf16 units, as a short description; "none" without them."""
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return "none"
        major, minor = torch.cuda.get_device_capability(dev)
        # bf16 tensor cores arrived with compute capability 8.0 (Ampere).
        return f"cuda sm_{major}{minor} tensor cores" if major >= 8 else "none"
    if dev.type != "cpu":
        return "none"
    flags = _cpu_flags()
    found = [f for f in _CPU_BF16_FLAGS if f in flags]
    return " ".join(found) if found else "none"


@functools.lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def resolve_precision(
    requested: str, device: torch.device | str, hidden: int = 256, batch_size: int = 256
) -> PrecisionChoice:
    """Resolve `requested` (fp32, bf16, auto) on `device` for networks of width `hidden`
    trained on batches of `batch_size`. An explicit fp32 or bf16 is taken as asked (bf16
    without bf16 units runs, slowly, in emulation); auto is measured once per process and
    shape."""
    import torch

    check_precision(requested)
    dev = torch.device(device)
    hardware = bf16_hardware(dev)
    if requested != "auto":
        return PrecisionChoice(requested, requested, str(dev), hardware, None)
    if hardware == "none":
        return PrecisionChoice("auto", "fp32", str(dev), hardware, None)
    speedup = probe_speedup(str(dev), hidden, batch_size)
    chosen = "bf16" if speedup >= AUTO_MIN_SPEEDUP else "fp32"
    return PrecisionChoice("auto", chosen, str(dev), hardware, round(speedup, 3))


@functools.lru_cache(maxsize=8)
def probe_speedup(device: str, hidden: int, batch_size: int, rounds: int = 7) -> float:
    """bf16 over fp32 speed of one hidden-layer product, (hidden, hidden) @ (hidden, batch),
    each the best of `rounds` interleaved timings.

    On CPU it runs on one thread: the question is what the cores' units do, and a product
    split over threads on a busy machine mostly times how soon the scheduler runs the other
    thread (measured: a 1.02x "speed-up" at a load of 7 on 2 cores with 2 threads, 3.9x with
    one)."""
    import torch

    dev = torch.device(device)
    threads = torch.get_num_threads()
    if dev.type == "cpu":
        torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        w = torch.randn(hidden, hidden, generator=gen).to(dev)
        x = torch.randn(hidden, batch_size, generator=gen).to(dev)
        operands = {"fp32": (w, x), "bf16": (w.bfloat16(), x.bfloat16())}
        reps = 10
        best = {"fp32": float("inf"), "bf16": float("inf")}
        for a, b in operands.values():  # warm-up: first calls pick and prepare kernels
            for _ in range(5):
                torch.mm(a, b)
        for _ in range(rounds):
            for name, (a, b) in operands.items():
                _sync(dev)
                t0 = time.perf_counter()
                for _ in range(reps):
                    torch.mm(a, b)
                _sync(dev)
                best[name] = min(best[name], (time.perf_counter() - t0) / reps)
    finally:
        torch.set_num_threads(threads)
    return best["fp32"] / best["bf16"]


def _sync(dev: torch.device) -> None:
    import torch

    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
