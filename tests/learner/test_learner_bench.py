"""bench_learner returns consistent figures and refuses an absent CUDA."""

from __future__ import annotations

import pytest
import torch

from learner import bench_learner


def test_bench_reports_full_update_rate() -> None:
    result = bench_learner(seconds=0.3, batch_size=32, hidden=32)
    assert result["device"] == "cpu" and result["batch_size"] == 32 and result["hidden"] == 32
    assert result["updates"] >= 1 and result["seconds"] >= 0.3
    assert result["updates_per_s"] == pytest.approx(result["updates"] / result["seconds"])
    assert 0 < result["sample_ms_per_update"] < result["ms_per_update"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")
def test_bench_refuses_missing_cuda() -> None:
    with pytest.raises(RuntimeError, match="CUDA is unavailable"):
        bench_learner(device="cuda", seconds=0.1)
    assert bench_learner(device="auto", seconds=0.05, batch_size=8, hidden=8)["device"] == "cpu"
