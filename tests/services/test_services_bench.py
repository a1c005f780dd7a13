"""``passive-rl bench train`` smoke test: tiny durations, printed keys only (no timing)."""

from __future__ import annotations

import pytest

from services import cli

TRAIN_KEYS = (
    "plain_loop_steps_per_s",
    "actors1_steps_per_s",
    "actors2_steps_per_s",
    "learner_updates_per_s",
    "ratio_actors2_to_actors1",
    "ratio_per_actor1_to_plain",
    "ratio_per_actor2_to_plain",
)


@pytest.fixture(autouse=True)
def _no_cluster(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)


def test_bench_train_prints_every_key(capsys):
    import ray

    assert cli.main(["bench", "train", "--seconds", "0.2", "--fragment", "10"]) == 0
    assert not ray.is_initialized()  # the local Ray it started is stopped again
    out = capsys.readouterr().out
    assert out.startswith("bench train [agnostic, fragment 10")
    lines = {line.split()[0]: line.split()[1] for line in out.splitlines()[1:] if line.strip()}
    assert set(lines) == set(TRAIN_KEYS)
    for key in TRAIN_KEYS:
        assert float(lines[key].replace(",", "")) > 0


def test_bench_bad_input_exit_2(capsys):
    assert cli.main(["bench", "train", "--fragment", "0"]) == 2
    assert "--fragment=0" in capsys.readouterr().err
    assert cli.main(["bench", "train", "--config", "nope", "--seconds", "0.1"]) == 2
    assert cli.main(["bench", "train", "--seconds", "0"]) == 2


def test_bench_choices_keep_sim_and_learner():
    parser = cli.build_parser()
    for what in ("sim", "learner", "train"):
        assert parser.parse_args(["bench", what]).what == what
