"""``passive-rl bench train`` smoke test: tiny durations, printed keys only (no timing)."""

from __future__ import annotations

import pytest

from services import cli

# Real processes on real sessions: the end-to-end part of the suite.
pytestmark = pytest.mark.slow

#: Labels of the rows `bench train` prints, each with a positive rate.
TRAIN_ROWS = (
    "plain loop in this process",
    "1 rollout actor",
    "2 rollout actors",
    "learner only",
    "2 seeds in one learner",
    "2 seeds, learner on 1 thread",
    "2 seeds, pre-training",
    "training",
)


@pytest.fixture(autouse=True)
def _no_cluster(monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", "local")  # a Ray of its own


def test_bench_train_prints_every_key(capsys):
    import ray

    # A group of 2 (5 by default) keeps the test short; the labels follow the group.
    args = ["bench", "train", "--seconds", "0.2", "--fragment", "10", "--group", "2"]
    assert cli.main([*args, "--rounds", "2"]) == 0
    assert not ray.is_initialized()  # the local Ray it started is stopped again
    out = capsys.readouterr().out
    assert out.startswith("bench train [agnostic, fragment 10")
    assert "; medians of 2 rounds]" in out.splitlines()[0]
    rates = [line for line in out.splitlines()[1:] if "/s" in line]
    assert len(rates) == 9
    for label in TRAIN_ROWS:
        assert any(label in line for line in rates), label
    for line in rates:
        value = next(t for t in line.split() if t.replace(",", "").replace(".", "").isdigit())
        assert float(value.replace(",", "")) > 0, line
    # Every training run says how much of its steady time the learner spent in its chunks.
    busy = [line.split("learner busy ")[1] for line in rates if "learner busy " in line]
    assert len(busy) == 3 and all(0 < float(b.split()[0]) <= 100 for b in busy), busy
    # ... and the cores each role used in that time: the learner trained through all of it.
    lines = [line.strip() for line in out.splitlines()]
    cores = [line.split(": ", 1)[1] for line in lines if line.startswith("cores used: ")]
    assert len(cores) == 3, out
    for line in cores:
        used = dict(part.rsplit(" ", 1) for part in line.split(";")[0].split(", "))
        assert set(used) == {"learner", "rollout actors", "driver", "Ray"}, line
        assert float(used["learner"]) > 0 and all(float(v) >= 0 for v in used.values()), line
    assert "group of 2 / 1 seed, training end to end:" in out
    assert "end to end over the learner alone: 1 seed " in out
    per_core = next(x for x in out.splitlines() if "per core the learner had: 1 seed " in x)
    assert float(per_core.split("1 seed ")[1].split(",")[0]) > 0, per_core
    # Each round's own ratios, two of them, beside the medians.
    for name in ("1 seed", "2 seeds"):
        line = next(x for x in out.splitlines() if f"{name}, round by round:" in x)
        ratios = [float(v) for v in line.split(":")[1].split(",")]
        assert len(ratios) == 2 and all(v > 0 for v in ratios), line


def test_bench_bad_input_exit_2(capsys):
    assert cli.main(["bench", "train", "--fragment", "0"]) == 2
    assert "--fragment=0" in capsys.readouterr().err
    assert cli.main(["bench", "train", "--config", "nope", "--seconds", "0.1"]) == 2
    assert cli.main(["bench", "train", "--seconds", "0"]) == 2
    assert cli.main(["bench", "train", "--group", "1"]) == 2
    assert "--group=1" in capsys.readouterr().err
    assert cli.main(["bench", "train", "--rounds", "0"]) == 2
    assert "--rounds=0" in capsys.readouterr().err


def test_bench_choices_keep_sim_and_learner():
    parser = cli.build_parser()
    for what in ("sim", "learner", "train"):
        assert parser.parse_args(["bench", what]).what == what


def test_bench_sim_prints_sleep_beside_awake(capsys):
    from bench.sim import bench_sim

    out = bench_sim(0.5)
    text = capsys.readouterr().out
    assert "sleeping off" in text and "sleeping on is" in text
    for key in ("bare_mj_step_ticks_per_s", "python_env_steps_per_s", "sleep_off_env_steps_per_s"):
        assert out[key] > 0, key
    assert out["sleep_speedup"] > 0
