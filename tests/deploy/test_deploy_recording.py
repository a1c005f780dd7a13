"""The Rerun recorder batches per-tick traces and the recording reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.recording import (
    LIMITS,
    SCALARS,
    EnergyRecorder,
    RerunSink,
    parse_sink,
    read_blueprint,
    read_entities,
    read_scalars,
    read_views,
)


def test_recorder_round_trip(tmp_path):
    path = tmp_path / "rec.rrd"
    rec = EnergyRecorder(path, flow_limit=-0.5, force_limit=40.0, chunk=50, path_every=10)
    rec.marker(0, "episode 0 start", episode=0)
    for t in range(1, 121):
        rec.record(t, 6.0 - t * 1e-3, -0.1, 1.0, 300.0, 400.0, 1.5, np.array([0.4, 0.1]))
        rec.pump()
    rec.marker(120, "episode 0 end: time_limit")
    rec.close()
    rows = read_entities(path)
    for name in SCALARS:
        assert rows[f"/{name}"] == 120, rows
    assert rows["/tool/path"] == 12
    assert rows["/events"] == 3  # started, episode start, episode end
    assert rows["/episode/index"] == 1
    for name in LIMITS:
        assert rows[f"/{name}"] >= 2, (name, rows)
    _, e_up = read_scalars(path, "tank/energy_up")
    assert set(e_up) == {6.0}
    ticks, energy = read_scalars(path, "tank/energy")
    np.testing.assert_array_equal(ticks, np.arange(1, 121))
    np.testing.assert_allclose(energy, 6.0 - ticks * 1e-3)


def test_maze_walls_and_blueprint_read_back(tmp_path):
    from maze.scene import MazeLayout

    path = tmp_path / "bp.rrd"
    rec = EnergyRecorder(path, flow_limit=-0.5, force_limit=40.0, chunk=10)
    for t in range(1, 21):
        rec.record(t, 5.0, -0.1, 1.0, 300.0, 300.0, 1.0, np.array([0.4, 0.0]))
    rec.close()
    static = read_entities(path, static=True)
    assert static["/maze/walls"] == 1 and static["/maze/goal"] == 1, static
    assert static["/tank/energy"] == 1  # its SeriesLines style
    assert read_entities(path)["/tank/energy"] == 20  # temporal rows unchanged by the style
    from rerun.chunk import RrdReader

    walls = next(c for c in RrdReader(str(path)).stream() if c.entity_path == "/maze/walls")
    batch = walls.to_record_batch()
    col = next(n for n in batch.schema.names if n.endswith("Boxes2D:centers"))
    centers = np.array(batch.column(col).to_pylist()[0])
    lay = MazeLayout()
    assert centers.shape == (len(lay.walls()), 2)
    np.testing.assert_allclose(centers[0], lay.to_world(np.array(lay.walls()[0][1])))
    # The default blueprint is stored next to the recording, in its own store.
    bp = read_blueprint(path)
    assert "/viewport" in bp and sum(k.startswith("/view/") for k in bp) >= 7, bp
    # Without a blueprint the recording is the same.
    path2 = tmp_path / "nobp.rrd"
    EnergyRecorder(path2, flow_limit=-0.5, force_limit=40.0, blueprint=False).close()
    assert read_blueprint(path2) == {}
    assert read_entities(path2, static=True)["/maze/walls"] == 1


def _loopback_listeners(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on ``port``."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.read().splitlines()[1:]:
                fields = line.split()
                addr, hex_port = fields[1].rsplit(":", 1)
                if fields[3] == "0A" and int(hex_port, 16) == port:
                    out.append(addr)
    return out


def test_serve_binds_loopback_only(tmp_path):
    import os
    import sys

    from deploy.subprocesses import free_port

    if not sys.platform.startswith("linux") or not os.path.exists("/proc/net/tcp"):
        pytest.skip("reads /proc/net/tcp")
    port = free_port()
    rec = EnergyRecorder(parse_sink(f"serve:{port}"), flow_limit=-0.5, force_limit=40.0)
    try:
        # The path after the port is the SDK's (/proxy up to 0.4x, /relay in later ones).
        assert rec.uri.startswith(f"rerun+http://127.0.0.1:{port}/"), rec.uri
        assert rec.path is None
        listeners = _loopback_listeners(port)
        assert listeners == ["0100007F"], listeners  # 127.0.0.1, not 0.0.0.0 or ::
        rec.record(1, 5.0, -0.1, 1.0, 300.0, 300.0, 1.0, np.array([0.4, 0.0]))
    finally:
        rec.close()


def test_parse_sink():
    assert parse_sink(None) is None
    assert parse_sink("save:a/b.rrd") == RerunSink("save", path=Path("a/b.rrd"))
    assert str(parse_sink("save:a/b.rrd")) == "save:a/b.rrd"
    assert parse_sink("spawn") == RerunSink("spawn", port=9876)
    assert parse_sink("spawn:9000") == RerunSink("spawn", port=9000)
    assert parse_sink("serve") == RerunSink("serve", port=9876)
    assert parse_sink("serve:9100") == RerunSink("serve", port=9100)
    assert parse_sink("serve:127.0.0.1:9100") == RerunSink("serve", port=9100)
    assert parse_sink("serve:localhost:9100").port == 9100
    for bad in (
        "save:",
        "spawn:",
        "spawn:x",
        "serve:",
        "serve:0",
        "serve:70000",
        "connect:x",
        "spawnx",
        "",
    ):
        with pytest.raises(ValueError):
            parse_sink(bad)
    with pytest.raises(ValueError, match=r"127\.0\.0\.1 only"):
        parse_sink("serve:0.0.0.0:9876")


def test_cli_accepts_the_sinks():
    import argparse

    from services import deploy_cli

    parser = argparse.ArgumentParser()
    deploy_cli.add_parser(parser.add_subparsers(dest="command"))
    for spec in ("save:x.rrd", "spawn", "spawn:9000", "serve", "serve:9100"):
        args = parser.parse_args(["control", "--rerun", spec, "--timing", "t.npz"])
        assert args.rerun == spec and args.timing == "t.npz"
        assert parse_sink(args.rerun).kind == spec.split(":")[0]
    # A refused sink is an error before anything starts (exit code 2).
    assert deploy_cli.main(["control", "--rerun", "serve:0.0.0.0:9876"]) == 2


def test_robot_in_3d_reads_back_as_the_physics_posed_it(tmp_path):
    """The scene's geoms once, then every body's pose every pose_every ticks: the transforms
    read back are MuJoCo's xpos / xquat at those ticks, the capsules are placed as MuJoCo's,
    and the blueprint has the 3-D view."""
    import gymnasium as gym

    import maze  # noqa: F401  (registers the env)
    from deploy.recording import read_column

    env = gym.make("PassiveMaze-v0").unwrapped
    env.reset(seed=3)
    path = tmp_path / "arm.rrd"
    rec = EnergyRecorder(path, flow_limit=-0.5, force_limit=40.0, chunk=50, scene=env.model)
    link7 = env.model.body("link7").id
    expected = {}
    env.command(np.array([0.03, 0.02, 800.0, 400.0]))
    for t in range(1, 121):
        env.run_ticks(1)
        rec.record(t, 5.0, -0.1, 1.0, 800.0, 400.0, 1.0, env.data.site_xpos[env.scene.tip_site])
        if t % rec.pose_every == 0:
            tip = env.data.site_xpos[env.scene.tip_site]
            rec.record_pose(t, env.data, tip, env.external_wrench()[:3])
            expected[t] = (env.data.xpos[link7].copy(), env.data.xquat[link7].copy(), tip.copy())
        rec.pump()
    rec.close()
    ticks, pos = read_column(path, "world/link7", "Transform3D:translation")
    _, quat = read_column(path, "world/link7", "Transform3D:quaternion")
    assert list(ticks) == sorted(expected) == [20, 40, 60, 80, 100, 120]
    for t, p, q in zip(ticks, pos, quat, strict=True):
        xpos, xquat, _ = expected[int(t)]
        np.testing.assert_allclose(p[0], xpos, atol=1e-6)
        np.testing.assert_allclose(q[0], [*xquat[1:], xquat[0]], atol=1e-6)  # (x, y, z, w)
    assert not np.allclose(pos[0][0], pos[-1][0])  # the arm moved
    ticks, tips = read_column(path, "world/tool_path", "Points3D:positions")
    np.testing.assert_allclose(tips[-1][0], expected[120][2], atol=1e-6)
    # A capsule runs from its translation along its +z by its length: MuJoCo's ends.
    _, starts = read_column(path, "world/link7/geoms/capsules", "Capsules3D:translations")
    _, lengths = read_column(path, "world/link7/geoms/capsules", "Capsules3D:lengths")
    g = next(g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] == link7)
    half = env.model.geom_size[g][1]
    rot = np.zeros(9)
    import mujoco

    mujoco.mju_quat2Mat(rot, env.model.geom_quat[g])
    axis = rot.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(starts[0][0], env.model.geom_pos[g] - half * axis, atol=1e-6)
    assert lengths[0][0] == pytest.approx(2 * half)
    static = read_entities(path, static=True)
    assert static["/world/table/geoms/boxes"] == 1 and static["/world/tool/geoms/cylinders"] == 1
    views = read_views(path)
    assert ("3D", "Robot (3-D)", "/world") in views, views
    assert sum(v[0] == "TimeSeries" for v in views) == 5 and any(v[0] == "2D" for v in views)
    plain = tmp_path / "plain.rrd"
    EnergyRecorder(plain, flow_limit=-0.5, force_limit=40.0).close()  # no scene: no 3-D view
    assert not any(v[0] == "3D" for v in read_views(plain)) and read_views(plain)
