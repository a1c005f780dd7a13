"""``bench_deploy``: the real server and controller for a few seconds; keys, not numbers."""

from __future__ import annotations

import pytest

from bench.deploy import GOALS, bench_deploy, print_bench_deploy

STATS = {"n", "p50", "p99", "max"}


@pytest.mark.slow
def test_bench_deploy_short_run(tmp_path, checkpoint, capsys):
    res = bench_deploy(3.0, ping_count=50, checkpoint=checkpoint, out_dir=tmp_path)
    for key in (
        "duration_s",
        "policy_rate_hz",
        "layer",
        "ticks",
        "ticks_per_s",
        "missed_deadlines",
        "missed_share",
        "actions_applied",
        "observations_published",
        "hold_ticks",
        "dropped",
        "goals",
        "goal_text",
        "machine",
        "control_summary",
    ):
        assert key in res, key
    for key in (
        "tick_period_ms",
        "period_error_ms",
        "obs_to_action_ms",
        "action_age_ms",
        "inference_ms",
        "policy_inference_ms",
        "obs_to_server_ms",
        "server_to_applied_ms",
    ):
        assert set(res[key]) == STATS, (key, res[key])
    # The server's own record of the policy's time covers every answer it sent.
    assert res["policy_inference_ms"]["n"] >= res["actions_applied"] > 0
    assert res["policy_inference_ms"]["p50"] <= res["inference_ms"]["p50"]
    assert res["inference_engine"] == "numpy"
    # The parts add up: to the server, in the server, back and waiting for a tick.
    parts = (
        res["obs_to_server_ms"]["p50"],
        res["inference_ms"]["p50"],
        res["server_to_applied_ms"]["p50"],
    )
    assert all(p > 0 for p in parts), parts
    assert res["obs_to_server_ms"]["n"] == res["obs_to_action_ms"]["n"]
    assert set(res["zenoh"]) == {"pubsub_rtt_ms", "query_rtt_ms", "lost"}
    assert res["zenoh"]["pubsub_rtt_ms"]["n"] + res["zenoh"]["query_rtt_ms"]["n"] > 0
    assert set(res["goals"]) == set(GOALS)
    assert res["duration_s"] == 3.0 and res["control_summary"]["exit"] == "duration"
    assert 0 < res["tick_period_ms"]["n"] <= res["ticks"]
    assert res["actions_applied"] > 0, res["control_summary"]
    assert res["obs_to_action_ms"]["n"] == res["actions_applied"]
    assert (tmp_path / "timing.npz").is_file() and (tmp_path / "control.json").is_file()
    print_bench_deploy(res)
    out = capsys.readouterr().out
    for text in (
        "tick period",
        "obs -> action",
        "policy inference",
        "zenoh pub/sub RTT",
        *GOALS.values(),
    ):
        assert text in out, text
