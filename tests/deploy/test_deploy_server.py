"""The policy server without the network: answering, dropping, hot checkpoint switching."""

from __future__ import annotations

import shutil
import threading
import time

import numpy as np

from deploy import protocol as P
from deploy.server import PolicyServer


def test_handle_drops_and_hot_switch(tmp_path, checkpoint):
    from actors.agents import maze_agent_config
    from learner import Agent, save_checkpoint

    ckpt = tmp_path / "ckpt"
    shutil.copytree(checkpoint, ckpt)
    server = PolicyServer(ckpt)
    obs = np.zeros(9, np.float32)
    obs[6:] = (0.5, 0.0, 0.1)
    out = server.handle(P.encode_observation(11, 1234, 2, obs))
    act = P.decode_action(out)
    assert (act.seq, act.t_obs_ns, act.episode, act.policy_version) == (11, 1234, 2, 0)
    assert np.all(np.abs(act.action) <= 1)
    assert server.handle(b"garbage") is None
    assert server.handle(P.encode_observation(1, 1, 0, obs)[:-2]) is None
    info = server.info()
    assert info["counters"]["actions"] == 1 and info["counters"]["observations"] == 3
    assert info["counters"]["dropped"] == {"bad_magic": 1, "truncated": 1}

    stop = threading.Event()
    watcher = threading.Thread(target=server.watch, args=(stop, 0.05), daemon=True)
    watcher.start()
    try:
        newer = Agent(maze_agent_config(seed=1))
        newer.version = 3
        save_checkpoint(ckpt, newer)
        end = time.monotonic() + 30
        while server._pending is None and time.monotonic() < end:
            time.sleep(0.02)
        assert server.swap() and server.policy_version == 3
        out = server.handle(P.encode_observation(12, 1, 2, obs))
        assert P.decode_action(out).policy_version == 3
        # A damaged checkpoint is counted and the current policy keeps serving.
        (ckpt / "weights.safetensors").write_bytes(b"x")
        meta = (ckpt / "meta.json").read_text()
        (ckpt / "meta.json").write_text(meta.replace('"weights_sha256": "', '"weights_sha256": "0'))
        while server.reload_errors == 0 and time.monotonic() < end:
            time.sleep(0.02)
        assert server.reload_errors == 1 and server._pending is None
        assert server.policy_version == 3
    finally:
        stop.set()
        watcher.join(timeout=5)


def test_serves_any_maze_agent_and_refuses_other_shapes(tmp_path):
    import pytest

    from actors.agents import maze_agent_config
    from learner import Agent, AgentConfig, CheckpointError, save_checkpoint

    # A critic that sees wrench and position (the ablation) serves like the paper's.
    save_checkpoint(tmp_path / "pos", Agent(maze_agent_config(risk_state="wrench+position")))
    server = PolicyServer(tmp_path / "pos")
    act = P.decode_action(server.handle(P.encode_observation(1, 1, 0, np.zeros(9, np.float32))))
    assert act.seq == 1
    # An agent of another observation size does not fit the wire format.
    save_checkpoint(tmp_path / "other", Agent(AgentConfig(obs_dim=10, hidden=16)))
    with pytest.raises(CheckpointError, match="obs_dim"):
        PolicyServer(tmp_path / "other")
