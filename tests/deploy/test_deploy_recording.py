"""The Rerun recorder batches per-tick traces and the recording reads back."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.recording import SCALARS, EnergyRecorder, parse_sink, read_entities, read_scalars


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
    assert rows["/tank/flow_limit"] >= 2
    ticks, energy = read_scalars(path, "tank/energy")
    np.testing.assert_array_equal(ticks, np.arange(1, 121))
    np.testing.assert_allclose(energy, 6.0 - ticks * 1e-3)


def test_parse_sink():
    assert parse_sink(None) is None
    assert str(parse_sink("save:a/b.rrd")) == "a/b.rrd"
    for bad in ("spawn", "save:", "connect:x"):
        with pytest.raises(ValueError):
            parse_sink(bad)
