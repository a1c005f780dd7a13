"""Offline data records its setpoint semantics, and pre-training refuses data of the other."""

from __future__ import annotations

import pytest

from offline_data.collect import collect
from offline_data.dataset import load
from training.pretrain import offline_risk_records


def test_collection_records_the_setpoint_and_pretraining_checks_it(tmp_path):
    path = collect(
        60,
        tmp_path / "ds",
        workers=1,
        seed=0,
        progress=False,
        in_process=True,
        setpoint="integrated",
    )
    assert load(path).setpoint == "integrated"
    with pytest.raises(ValueError, match="integrated setpoint"):
        offline_risk_records(path, "agnostic", setpoint="measured")


def test_unknown_setpoint_is_refused(tmp_path):
    with pytest.raises(ValueError, match="setpoint"):
        collect(10, tmp_path / "ds", workers=1, progress=False, in_process=True, setpoint="x")
