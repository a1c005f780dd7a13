"""The dataset format: round trip, Minari compatibility, atomic writes, refusal of anything that
is not a complete, unmodified dataset. Data from one real (Ray-free) worker stream."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

import offline_data.storage as storage_mod
from offline_data.behaviour import DEFAULT_PARAMS, BehaviourParams
from offline_data.collect import WorkerStream, assemble
from offline_data.dataset import (
    BLOCK,
    COLUMNS,
    DatasetError,
    check_table,
    load,
    save,
    verify,
)

COLLECTION = {"seed": 11, "workers": 1, "fragment": 250}


@pytest.fixture(scope="module")
def table():
    stream = WorkerStream(0, seed=11)
    return assemble([[stream.collect(200), stream.collect(150)]])


@pytest.fixture(scope="module")
def written(table, tmp_path_factory):
    return save(
        table,
        tmp_path_factory.mktemp("ds") / "data",
        collection=COLLECTION,
        behaviour=DEFAULT_PARAMS,
    )


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _arrow_files(root: Path) -> list[Path]:
    return sorted(root.glob("*/*.arrow"))


def test_round_trip_arrays_and_metadata(table, written):
    ds = load(written)
    assert set(ds.arrays) == set(COLUMNS)
    for name, arr in table.items():
        assert ds.arrays[name].dtype == arr.dtype, name
        np.testing.assert_array_equal(ds.arrays[name], arr, err_msg=name)
    assert len(ds) == 350 and ds.obs.shape == (350, 9) and ds.action.shape == (350, 4)
    assert ds.obs.dtype == np.float32 and ds.action.dtype == np.float32
    block = ds.block
    assert block["format"] == "passive-rl-offline" and block["format_version"] == 1
    assert block["collection"] == COLLECTION
    assert ds.behaviour == DEFAULT_PARAMS
    assert block["env"]["id"] == "PassiveMaze-v0" and block["env"]["version"] == 0
    assert block["collection_config"]["name"] == "agnostic"
    assert block["thresholds"]["force_limit"] == 40.0
    assert block["counts"]["transitions"] == 350
    assert block["counts"]["episodes"] == ds.episodes
    assert block["counts"]["violations"]["force"] == int(table["cost_force"].sum())
    assert block["relabel_check"]["budget_label_mismatches"] == 0
    assert block["relabel_check"]["flow_label_mismatches"] == 0
    for key in ("created", "package_version", "served_configs", "columns", "files"):
        assert key in block
    # Loading again gives the same metadata; saving the loaded data again gives the same data.
    assert load(written).metadata == ds.metadata


def test_resave_of_loaded_data_is_identical(written, tmp_path):
    ds = load(written)
    again = load(
        save(
            ds.arrays, tmp_path / "again", collection=ds.block["collection"], behaviour=ds.behaviour
        )
    )
    for name in COLUMNS:
        np.testing.assert_array_equal(again.arrays[name], ds.arrays[name], err_msg=name)
    a, b = dict(ds.block), dict(again.block)
    for key in ("created", "metadata_sha256"):
        a.pop(key), b.pop(key)
    assert a == b  # same files, same checksums: the writer is deterministic


def test_minari_reads_it_as_a_standard_dataset(table, written):
    minari = pytest.importorskip("minari")
    m = minari.MinariDataset(written)
    assert m.total_steps == 350 and m.total_episodes == int(table["episode"][-1]) + 1
    ep = next(iter(m.iterate_episodes()))
    n = len(ep.rewards)
    np.testing.assert_array_equal(ep.observations[:-1], table["obs"][:n])
    np.testing.assert_array_equal(ep.infos["cost_flow"][1:], table["cost_flow"][:n])
    assert m.spec.env_spec.id == "PassiveMaze-v0"
    assert m.spec.env_spec.kwargs["tank_mode"] == "monitor"


def test_crash_mid_write_leaves_nothing(table, tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError("disk on fire")

    monkeypatch.setattr(storage_mod, "_write_episodes", boom)
    with pytest.raises(OSError, match="disk on fire"):
        save(table, tmp_path / "crashed", collection=COLLECTION, behaviour=DEFAULT_PARAMS)
    assert not (tmp_path / "crashed").exists()
    assert list(tmp_path.iterdir()) == []  # the temporary directory is gone too


def test_crash_while_overwriting_keeps_the_old_dataset(table, written, tmp_path, monkeypatch):
    target = _copy(written, tmp_path / "data")
    before = verify(target)
    monkeypatch.setattr(
        storage_mod, "_fsync_tree", lambda root: (_ for _ in ()).throw(KeyboardInterrupt())
    )
    with pytest.raises(KeyboardInterrupt):
        save(table, target, collection=COLLECTION, behaviour=DEFAULT_PARAMS, overwrite=True)
    assert verify(target) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_existing_path_needs_overwrite(table, written, tmp_path):
    target = _copy(written, tmp_path / "data")
    with pytest.raises(DatasetError, match="already exists"):
        save(table, target, collection=COLLECTION, behaviour=DEFAULT_PARAMS)
    save(table, target, collection={"seed": 99}, behaviour=DEFAULT_PARAMS, overwrite=True)
    assert load(target).block["collection"] == {"seed": 99}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_truncated_array_file_is_refused(written, tmp_path):
    target = _copy(written, tmp_path / "data")
    f = _arrow_files(target)[0]
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated") as exc:
        load(target)
    assert str(target) in str(exc.value) and f.relative_to(target).as_posix() in str(exc.value)


def test_the_error_survives_a_copy_and_a_pickle(tmp_path):
    # Ray copies and pickles an exception raised in a trial; a copy that lost `problem` made
    # Ray report a TypeError instead of the dataset's own message.
    import copy
    import pickle

    with pytest.raises(DatasetError) as exc:
        load(tmp_path / "nothing")
    for again in (copy.copy(exc.value), pickle.loads(pickle.dumps(exc.value))):
        assert type(again) is DatasetError and str(again) == str(exc.value)
        assert (again.path, again.problem) == (exc.value.path, exc.value.problem)


def test_corrupted_array_file_is_refused(written, tmp_path):
    target = _copy(written, tmp_path / "data")
    f = _arrow_files(target)[-1]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupted"):
        load(target)


def test_edited_metadata_is_refused(written, tmp_path):
    target = _copy(written, tmp_path / "data")
    meta_path = target / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta[BLOCK]["thresholds"]["force_limit"] = 50.0
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="modified"):
        load(target)
    meta_path.write_text(meta_path.read_text()[:100])
    with pytest.raises(DatasetError, match="not valid JSON"):
        load(target)


def test_missing_and_unexpected_files_are_refused(written, tmp_path):
    target = _copy(written, tmp_path / "a")
    (target / "0" / "stray.arrow").write_bytes(b"\0" * 10)
    with pytest.raises(DatasetError, match="unexpected files"):
        load(target)
    target = _copy(written, tmp_path / "b")
    os.remove(_arrow_files(target)[0])
    with pytest.raises(DatasetError, match="missing"):
        load(target)


def test_foreign_files_and_directories_are_refused(tmp_path):
    rng = np.random.default_rng(0)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(rng.bytes(4096))
    with pytest.raises(DatasetError, match="is a file") as exc:
        load(junk)
    assert str(junk) in str(exc.value)
    with pytest.raises(DatasetError, match="no such"):
        load(tmp_path / "nothing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match=r"no metadata\.json"):
        load(empty)
    other = tmp_path / "other"
    other.mkdir()
    (other / "metadata.json").write_text(json.dumps({"dataset_id": "x/y-v0", "total_steps": 3}))
    with pytest.raises(DatasetError, match="not a passive-rl-offline dataset"):
        load(other)
    (other / "metadata.json").write_bytes(rng.bytes(256))
    with pytest.raises(DatasetError):
        load(other)
    assert issubclass(DatasetError, ValueError)


def test_malformed_tables_are_rejected(table, tmp_path):
    bad = dict(table)
    bad.pop("cost_flow")
    with pytest.raises(ValueError, match="lacks columns"):
        save(bad, tmp_path / "x", collection={}, behaviour=DEFAULT_PARAMS)
    bad = dict(table, terminal=np.zeros_like(table["terminal"]))
    bad["truncated"] = np.zeros_like(table["truncated"])
    with pytest.raises(ValueError, match="must end with terminal or truncated"):
        check_table(bad)
    bad = dict(table, obs=table["obs"][:, :8])
    with pytest.raises(ValueError, match="shape"):
        check_table(bad)
    assert not (tmp_path / "x").exists()


def test_labels_and_config_views(written):
    ds = load(written)
    cost, valid = ds.labels_for("agnostic")
    np.testing.assert_array_equal(cost, ds.cost_force)
    assert valid.all()
    view = ds.for_config("eb6-ef5")
    cost, valid = ds.labels_for("eb6-ef5")
    assert len(view["reward"]) == valid.sum()
    np.testing.assert_array_equal(view["cost"], cost[valid])
    # Each episode of the view ends at its first cost (terminal) or where the data ended.
    assert np.all(view["terminal"][view["cost"]])
    assert not ds.serves({"force_limit": 60.0}) and ds.serves("eb8-ef7")
    with pytest.raises(ValueError, match="above the collection"):
        ds.labels_for({"force_limit": 60.0})
    assert BehaviourParams.from_dict(ds.block["behaviour"]["params"]) == DEFAULT_PARAMS
    # --risk-cost force: the same records (budget and flow terminations included), costs of
    # the force violations only.
    every, force = ds.risk_records("eb6-ef5"), ds.risk_records("eb6-ef5", "force")
    np.testing.assert_array_equal(every["done"], force["done"])
    np.testing.assert_array_equal(force["cost"], view["cost_force"])
    assert force["cost"].sum() < every["cost"].sum()
    with pytest.raises(ValueError, match="cost='tank'"):
        ds.risk_records("eb6-ef5", "tank")


def test_adaptive_configs_are_not_served(written):
    from offline_data.dataset import check_config_served

    ds = load(written)
    served = ds.block["served_configs"]
    assert "not the self-adaptive tanks ad<B>, ad<B>-ef<F>" in served["rule"]
    assert served["adaptive"] is False
    for name in ("ad8", "ad6-ef5"):
        assert not ds.serves(name) and ds.serves("eb" + name[2:])
        for view in (ds.labels_for, ds.violations_for, ds.for_config, ds.risk_records):
            with pytest.raises(ValueError, match=f"config '{name}' has a self-adaptive"):
                view(name)
        with pytest.raises(ValueError, match=f"config '{name}' has a self-adaptive"):
            ds.summary((name,))
        with pytest.raises(ValueError, match=f"config '{name}' has a self-adaptive"):
            check_config_served(name)
    assert check_config_served("eb8-ef7").name == "eb8-ef7"
    with pytest.raises(ValueError, match="above the collection"):
        check_config_served({"force_limit": 60.0})
