"""The control loop in-process, with no server: episodes by time limit, hold throughout."""

from __future__ import annotations

import signal
import socket

from deploy.controller import ControlSettings, control
from deploy.recording import read_entities


def test_episodes_without_server_hold_and_end_by_time_limit(tmp_path):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    handler = signal.getsignal(signal.SIGINT)
    rrd = tmp_path / "e.rrd"
    s = control(ControlSettings(
        layer=True, episodes=2, max_episode_s=0.3, endpoint=f"tcp/127.0.0.1:{port}",
        rerun=f"save:{rrd}", summary=str(tmp_path / "s.json"), duration=60,
    ))
    assert signal.getsignal(signal.SIGINT) is handler  # restored
    assert s["exit"] == "episodes"
    assert s["episodes"] == 2 and s["episode_end"] == {"time_limit": 2}
    assert s["ticks"] == 600  # 2 x 300 ticks, whatever the timing
    assert s["actions_applied"] == 0 and s["hold_ticks"] == s["ticks"]
    assert s["observations_published"] == 6  # 10 Hz: ticks 0, 100, 200 of each episode
    assert (tmp_path / "s.json").is_file()
    rows = read_entities(rrd)
    assert rows["/tank/energy"] == 600
    assert rows["/episode/index"] == 2  # episodes 0 and 1 started
    assert rows["/events"] == 5  # started; episode 0 start, end; episode 1 start, end
