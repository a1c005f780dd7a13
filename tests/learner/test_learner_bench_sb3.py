"""`passive-rl bench sb3`: Stable-Baselines3's SAC beside this project's plain SAC, both
really trained on the maze for a short while (skipped without the optional SB3)."""

from __future__ import annotations

import builtins
from typing import Any

import pytest

from bench.sb3 import bench_sb3


def test_bench_sb3_refuses_without_sb3(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_sb3(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.startswith("stable_baselines3"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sb3)
    with pytest.raises(RuntimeError, match=r'pip install -e "\.\[bench\]"'):
        bench_sb3(0.1)


@pytest.mark.slow
def test_bench_sb3_measures_both_sides() -> None:
    pytest.importorskip("stable_baselines3")
    out = bench_sb3(0.5)
    for key in ("sb3_env_steps_per_s", "sb3_updates_per_s", "own_updates_per_s",
                "own_no_ray_env_steps_per_s", "own_ray_env_steps_per_s"):  # fmt: skip
        assert out[key] > 0, key
    assert out["ratio_no_ray"] == pytest.approx(
        out["own_no_ray_env_steps_per_s"] / out["sb3_env_steps_per_s"]
    )
