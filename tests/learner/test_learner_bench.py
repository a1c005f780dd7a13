"""bench_learner / bench_multi_learner: consistent figures, the limit's count, absent CUDA."""

from __future__ import annotations

import pytest
import torch

from bench.learner import (
    bench_learner,
    bench_multi_learner,
    bf16_ceiling,
    matmul_seconds,
    update_flops,
    update_gemms,
)
from learner import AgentConfig


def test_bench_reports_full_update_rate_and_the_matmul_limit() -> None:
    result = bench_learner(seconds=0.3, batch_size=32, hidden=32)
    assert result["device"] == "cpu" and result["batch_size"] == 32 and result["hidden"] == 32
    assert result["updates"] >= 1 and result["seconds"] >= 0.3
    assert result["updates_per_s"] == pytest.approx(result["updates"] / result["seconds"])
    assert 0 < result["sample_ms_per_update"] < result["ms_per_update"]
    # Best round at least the overall rate; ratio = best rate over the limit.
    assert result["best_updates_per_s"] >= result["updates_per_s"] * 0.999
    assert result["limit_updates_per_s"] == pytest.approx(1e3 / result["matmul_ms_per_update"])
    assert result["ratio_to_limit"] == pytest.approx(
        result["best_updates_per_s"] / result["limit_updates_per_s"]
    )
    assert 0 < result["ratio_to_limit_overall"] <= result["ratio_to_limit"] * 1.001


@pytest.mark.slow
def test_multi_seed_bench_counts_seed_updates() -> None:
    result = bench_multi_learner(seeds=3, seconds=0.3, batch_size=16, hidden=16)
    assert result["seeds"] == 3
    assert result["seed_updates_per_s"] == pytest.approx(3 * result["group_updates_per_s"])
    assert result["ratio_to_limit"] == pytest.approx(
        result["best_seed_updates_per_s"] / result["limit_updates_per_s"]
    )


def test_limit_counts_every_product_of_the_update() -> None:
    cfg = AgentConfig()  # 9-D observation, 6-D risk view, 4-D action, hidden 256
    macs_per_sample = sum(m * k * n * c for (m, k, n, _), c in update_gemms(cfg, 1).items())
    # Forward passes: policy 3x (two targets, one trained), twin critics 3x (target,
    # trained, frozen), twin safety heads 3x, recovery 1x; backward as the update needs.
    h, a = 256, 4
    policy, critic, safety, recovery = (
        9 * h + h * h + h * 2 * a,
        13 * h + h * h + h,
        10 * h + h * h + h,
        6 * h + h * h + h * 2 * a,
    )
    fwd = 3 * policy + 6 * critic + 6 * safety + recovery
    wgrad = 2 * critic + policy + 2 * safety + recovery
    dgrad_trained = 2 * (h * h + h) + (h * h + h * 2 * a) + 2 * (h * h + h) + (h * h + h * 2 * a)
    dgrad_frozen = 2 * critic + 2 * safety
    assert macs_per_sample == fwd + wgrad + dgrad_trained + dgrad_frozen
    assert update_flops(cfg, 256) == pytest.approx(1.12e9, rel=0.01)  # 2.2 M MACs per sample
    assert 0 < matmul_seconds(AgentConfig(hidden=16), 8, torch.device("cpu"), reps=1) < 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")
def test_bench_refuses_missing_cuda() -> None:
    with pytest.raises(RuntimeError, match="CUDA is unavailable"):
        bench_learner(device="cuda", seconds=0.1)
    with pytest.raises(RuntimeError, match="CUDA is unavailable"):
        bench_multi_learner(device="cuda", seconds=0.1)
    assert bench_learner(device="auto", seconds=0.05, batch_size=8, hidden=8)["device"] == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_bench_runs_on_cuda() -> None:
    result = bench_learner(device="cuda", seconds=0.3, batch_size=32, hidden=32)
    assert result["device"].startswith("cuda") and result["limit_updates_per_s"] > 0


def test_bench_reports_the_matrix_products_share_of_an_update() -> None:
    result = bench_multi_learner(seeds=2, seconds=0.2, batch_size=64, hidden=64)
    # The update is more than its products (activations, Adam, sampling), and they are a
    # real part of it.
    assert 0.05 < result["gemm_share"] < 1.0
    assert result["gemm_efficiency"] == pytest.approx(
        result["ratio_to_limit"] / result["gemm_share"]
    )


def test_the_bf16_ceiling_keeps_the_fp32_work_beside_the_products() -> None:
    # 10 ms fp32 update, 70 % of it products: 3 ms of other work stays when the products
    # shrink to the bf16 limit's 3.5 ms, so bf16 reaches 3.5 / 6.5 of that limit at most.
    got = bf16_ceiling(0.010, 0.7, 0.0035)
    assert got["fp32_rest_ms_per_update"] == pytest.approx(3.0)
    assert got["bf16_ceiling_ratio"] == pytest.approx(3.5 / 6.5)
    assert bf16_ceiling(0.010, 1.0, 0.0035)["bf16_ceiling_ratio"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"fp32_gemm_share=1\.5 must be in \[0, 1\]"):
        bf16_ceiling(0.010, 1.5, 0.0035)
    with pytest.raises(ValueError, match=r"fp32_step_s=0\.0"):
        bf16_ceiling(0.0, 0.5, 0.0035)


def test_a_bf16_bench_reports_its_ceiling_from_the_fp32_update_of_the_same_run() -> None:
    res = bench_learner(seconds=0.2, batch_size=32, hidden=32, precision="bf16")
    assert res["precision"]["precision"] == "bf16" and 0 < res["fp32_gemm_share"] < 1
    rest = (1 - res["fp32_gemm_share"]) / res["fp32_best_steps_per_s"]
    bf16_gemm = 1 / res["limit_bf16_updates_per_s"]
    assert res["fp32_rest_ms_per_update"] == pytest.approx(1e3 * rest)
    assert res["bf16_ceiling_ratio"] == pytest.approx(bf16_gemm / (bf16_gemm + rest))
    assert "bf16_ceiling_ratio" not in bench_learner(seconds=0.05, batch_size=8, hidden=8)
