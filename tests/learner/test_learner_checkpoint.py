"""Checkpoints: bit-exact round trip, atomic writes, and refusal of every bad input."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

import learner.checkpoint as ckpt
from learner import Agent, AgentConfig, CheckpointError, load_checkpoint, save_checkpoint

LEARNER_DIR = Path(__file__).resolve().parents[2] / "learner"
CFG = AgentConfig(hidden=64, batch_size=8)
SPACES = {"observation": {"shape": [9], "names": ["fx", "fy", "fz", "tx", "ty", "tz"]}}


def _trained_agent(cfg: AgentConfig = CFG) -> Agent:
    agent = Agent(cfg)
    rng = np.random.default_rng(0)
    n = 8
    obs = rng.normal(size=(n, 9)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    cost = np.array([1, 0, 0, 0, 1, 0, 0, 0], np.float32)
    task = {"obs": obs, "action": act, "reward": -cost, "next_obs": obs[::-1], "done": cost}
    risk = {"obs": obs, "action": act, "cost": cost, "next_obs": obs[::-1], "done": cost}
    for _ in range(3):
        agent.update(task, risk)
    agent.update_risk(risk)
    agent.act_batch(obs)  # advances the acting RNG, which must be restored too
    return agent


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Agent, Path]:
    agent = _trained_agent()
    return agent, save_checkpoint(tmp_path / "ckpt", agent, extra_meta={"spaces": SPACES})


def test_round_trip_is_bit_exact(saved: tuple[Agent, Path]) -> None:
    agent, path = saved
    assert sorted(p.name for p in path.iterdir()) == ["meta.json", "weights.safetensors"]
    loaded, meta = load_checkpoint(path, expected_config=CFG)
    sa, sb = agent.state_dict(), loaded.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and torch.equal(sa[k], sb[k]), k
    obs = np.random.default_rng(1).normal(size=(16, 9)).astype(np.float32)
    for deterministic in (False, True):
        a, ia = agent.act_batch(obs, deterministic)
        b, ib = loaded.act_batch(obs, deterministic)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ia["risk"], ib["risk"])
    assert loaded.config == agent.config
    assert (loaded.updates, loaded.risk_updates, loaded.version) == (3, 1, 4)

    assert meta["format_version"] == ckpt.FORMAT_VERSION
    assert meta["counters"] == {"updates": 3, "risk_updates": 1, "version": 4}
    assert set(meta["versions"]) == {"python", "torch", "numpy", "safetensors"}
    assert meta["extra"] == {"spaces": SPACES}
    assert AgentConfig.from_dict(meta["config"]) == CFG


def test_training_resumes_exactly_from_a_checkpoint(saved: tuple[Agent, Path]) -> None:
    agent, path = saved
    loaded, _ = load_checkpoint(path)
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(8, 9)).astype(np.float32)
    act = rng.uniform(-1, 1, (8, 4)).astype(np.float32)
    zeros = np.zeros(8, np.float32)
    task = {"obs": obs, "action": act, "reward": zeros, "next_obs": obs, "done": zeros}
    risk = {"obs": obs, "action": act, "cost": zeros, "next_obs": obs, "done": zeros}
    assert agent.update(task, risk) == loaded.update(task, risk)
    assert torch.equal(agent.actor.net[0].weight, loaded.actor.net[0].weight)


def test_overwrite_is_clean_and_a_failed_write_keeps_the_old_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "ckpt"
    first = Agent(CFG)
    save_checkpoint(path, first)
    second = _trained_agent()
    save_checkpoint(path, second)
    assert load_checkpoint(path)[0].updates == 3
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]  # no temp or old dirs left

    real_write = ckpt._write_synced

    def crash_on_meta(p: Path, data: bytes) -> None:
        if p.name == ckpt.META_FILE:
            raise OSError("disk full")
        real_write(p, data)

    monkeypatch.setattr(ckpt, "_write_synced", crash_on_meta)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, Agent(dataclasses.replace(CFG, seed=9)))
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]
    assert load_checkpoint(path)[0].updates == 3  # still the second, complete checkpoint


def test_truncated_weights_are_refused(saved: tuple[Agent, Path]) -> None:
    _, path = saved
    weights = path / ckpt.WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match=r"weights\.safetensors: SHA-256"):
        load_checkpoint(path)
    # Even with a matching hash (meta rewritten), the damaged file does not parse.
    meta = json.loads((path / ckpt.META_FILE).read_text())
    meta["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
    (path / ckpt.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(path)


def test_tensors_of_another_shape_are_refused(tmp_path: Path) -> None:
    # Weights of a hidden=64 agent under a meta.json that says hidden=256.
    path = save_checkpoint(tmp_path / "ckpt", Agent(CFG))
    meta = json.loads((path / ckpt.META_FILE).read_text())
    meta["config"]["hidden"] = 256
    (path / ckpt.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"weights\.safetensors.*shape \(64, 9\)"):
        load_checkpoint(path)


def test_missing_files_are_refused(saved: tuple[Agent, Path], tmp_path: Path) -> None:
    _, path = saved
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")
    (path / ckpt.WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"weights\.safetensors: missing"):
        load_checkpoint(path)
    (path / ckpt.META_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"meta\.json: missing"):
        load_checkpoint(path)


@pytest.mark.parametrize("kind", ["pickle", "torch_save"])
def test_pickles_are_refused_without_being_unpickled(
    saved: tuple[Agent, Path], kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, path = saved
    weights = path / ckpt.WEIGHTS_FILE
    if kind == "pickle":
        weights.write_bytes(pickle.dumps({"actor.net.0.weight": np.zeros(3)}))
    else:
        torch.save(Agent(CFG).state_dict(), weights)
    # Any attempt to unpickle would be a security hole: make it fail the test loudly.
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("unpickled"))
    monkeypatch.setattr(pickle, "load", lambda *a, **k: pytest.fail("unpickled"))
    with pytest.raises(CheckpointError, match="pickle"):
        load_checkpoint(path)


def test_bad_meta_is_refused(saved: tuple[Agent, Path]) -> None:
    _, path = saved
    meta_path = path / ckpt.META_FILE
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(CheckpointError, match="unknown format_version 99"):
        load_checkpoint(path)
    meta_path.write_text(json.dumps({**meta, "config": {**meta["config"], "gamma": 2.0}}))
    with pytest.raises(CheckpointError, match=r"invalid config.*gamma"):
        load_checkpoint(path)
    meta_path.write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"act_dim": 3}, "act_dim"),
        ({"risk_obs_idx": (0, 1, 2)}, "risk_obs_idx"),
        ({"obs_dim": 10, "risk_obs_idx": (0, 1, 2, 3, 4, 5, 9)}, "obs_dim"),
    ],
)
def test_expected_config_mismatch_is_refused(
    saved: tuple[Agent, Path], change: dict, field: str
) -> None:
    _, path = saved
    # A fresh config, not dataclasses.replace: resolved fields such as obs_offset follow obs_dim.
    expected = AgentConfig(hidden=CFG.hidden, batch_size=CFG.batch_size, **change)
    with pytest.raises(CheckpointError, match=rf"does not fit the expected config.*{field}"):
        load_checkpoint(path, expected_config=expected)
    # Hyperparameters outside the interface may differ (e.g. a fresh lr for fine-tuning).
    load_checkpoint(path, expected_config=dataclasses.replace(CFG, lr=1e-4), device="cpu")


def test_non_json_extra_meta_fails_before_writing(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="extra_meta"):
        save_checkpoint(tmp_path / "ckpt", Agent(CFG), extra_meta={"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_learner_sources_never_unpickle_nor_import_ray_or_mujoco() -> None:
    sources = sorted(LEARNER_DIR.rglob("*.py"))
    assert len(sources) >= 6
    for src in sources:
        text = src.read_text()
        assert "torch.load" not in text, src
        assert "pickle" not in {n.split(".")[0] for n in _imports(text)}, src
        # Ray only in the learner's actor wrapper (ARCHITECTURE.md); MuJoCo never.
        banned = ({"mujoco"} if src.name == "actor.py" else {"ray", "mujoco"}) & {
            n.split(".")[0] for n in _imports(text)
        }
        assert not banned, (src, banned)


def _imports(text: str) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names
