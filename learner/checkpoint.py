"""Checkpoints as a directory: weights.safetensors + meta.json. Never a pickle.

Layout of <dir>/:
    weights.safetensors  every tensor of Agent.state_dict() (networks, targets, alpha,
                         optimiser moments, counters, RNG states) under flat names
    meta.json            format version, config, counters, library versions, the weights
                         file's SHA-256, and the caller's `extra` (e.g. obs/action spaces)

Writes are atomic: both files go into a fresh temporary directory next to the target, are
fsynced, and the directory is renamed into place. A crash leaves either the previous
checkpoint or the new one under the final name, never a mix or a half-written file.
Loading reads only safetensors and JSON, so a checkpoint cannot execute code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import torch
from safetensors.torch import load as _safetensors_load
from safetensors.torch import save as _safetensors_save

from learner.agent import Agent
from learner.config import AgentConfig
from learner.lagrangian import LagrangianAgent, make_agent

FORMAT_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
META_FILE = "meta.json"

# Fields that decide what the networks read and write; a mismatch with what the caller's
# environment produces is an error, unlike e.g. a different learning rate.
_INTERFACE_FIELDS = (
    "obs_dim",
    "act_dim",
    "task_obs_idx",
    "risk_obs_idx",
    "algorithm",
    "constraints",
)


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, of an unknown format or does not fit the config."""


def save_checkpoint(
    path_dir: str | os.PathLike[str],
    agent: Agent | LagrangianAgent,
    extra_meta: dict[str, Any] | None = None,
    arrays: dict[str, dict[str, np.ndarray]] | None = None,
) -> Path:
    """Write agent's full state to `path_dir` atomically (replacing what was there).

    ``arrays`` are further files of the same checkpoint, each a ``.npz`` of plain arrays
    (``{file name: {array name: array}}``, e.g. the replays of a training run), written inside
    the same atomic replacement: a reader sees all of them with the weights or none."""
    final = Path(path_dir)
    # Serialise everything first, so a bad extra_meta fails before touching the disk.
    tensors = {k: v.detach().cpu().contiguous() for k, v in agent.state_dict().items()}
    blob = _safetensors_save(tensors)
    meta = {
        "format_version": FORMAT_VERSION,
        "config": agent.config.to_dict(),
        "counters": {
            "updates": agent.updates,
            "risk_updates": agent.risk_updates,
            "version": agent.version,
        },
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
        },
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "num_tensors": len(tensors),
        "created_unix": time.time(),
        "extra": extra_meta or {},
    }
    try:
        meta_text = json.dumps(meta, indent=2, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"extra_meta is not JSON-serialisable: {e}") from e

    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it owner-only; a checkpoint is meant to be shared
        _write_synced(tmp / WEIGHTS_FILE, blob)
        _write_synced(tmp / META_FILE, meta_text.encode())
        for name, data in (arrays or {}).items():
            with open(tmp / name, "wb") as f:
                np.savez(f, **data)
                f.flush()
                os.fsync(f.fileno())
        _fsync_dir(tmp)
        if final.exists():
            # os.replace cannot swap a non-empty directory: move the old one aside first.
            # Between the two renames the final name is briefly absent, never half-written.
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
            os.replace(final, old / "ckpt")
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load_checkpoint(
    path_dir: str | os.PathLike[str],
    *,
    expected_config: AgentConfig | None = None,
    device: str | None = None,
) -> tuple[Agent | LagrangianAgent, dict[str, Any]]:
    """Rebuild the agent saved in `path_dir` (the one its config's `algorithm` names, see
    `learner.make_agent`); returns (agent, meta).

    expected_config: the caller's config; a different observation/action interface (dims
    or index views) is refused. device: put the agent there instead of the saved device.
    Raises CheckpointError for every kind of bad checkpoint.
    """
    root = Path(path_dir)
    if not root.is_dir():
        what = "is not a directory" if root.exists() else "does not exist"
        raise CheckpointError(f"{root}: no checkpoint here ({what})")
    meta_path, weights_path = root / META_FILE, root / WEIGHTS_FILE

    meta = _read_meta(meta_path)
    try:
        config = AgentConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{meta_path}: invalid config: {e}") from e
    if expected_config is not None:
        diffs = [
            f"{f}: checkpoint {getattr(config, f)!r}, expected {getattr(expected_config, f)!r}"
            for f in _INTERFACE_FIELDS
            if getattr(config, f) != getattr(expected_config, f)
        ]
        if diffs:
            raise CheckpointError(
                f"{root}: checkpoint does not fit the expected config: " + "; ".join(diffs)
            )
    if device is not None:
        config = dataclasses.replace(config, device=device)

    tensors = _read_weights(weights_path, meta)
    agent = make_agent(config)
    try:
        agent.load_state_dict(tensors)
    except ValueError as e:
        raise CheckpointError(f"{weights_path}: {e}") from e
    return agent, meta


def _read_meta(meta_path: Path) -> dict[str, Any]:
    if not meta_path.is_file():
        raise CheckpointError(f"{meta_path}: missing")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_path}: not valid JSON: {e}") from e
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: expected a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_path}: unknown format_version {version!r} (this code reads {FORMAT_VERSION})"
        )
    for key in ("config", "weights_sha256"):
        if key not in meta:
            raise CheckpointError(f"{meta_path}: missing field {key!r}")
    return meta


def _read_weights(weights_path: Path, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path}: missing")
    blob = weights_path.read_bytes()
    # Name the common wrong formats: a pickle (protocol 2+ starts with 0x80) or a zip
    # archive, which is what torch.save writes. A safetensors file starts with its header's
    # length (u64, little-endian) and the header's "{": that length's low byte may be 0x80.
    header = int.from_bytes(blob[:8], "little")
    safetensors_like = len(blob) >= 9 and 8 + header <= len(blob) and blob[8:9] == b"{"
    if not safetensors_like and (blob[:1] == b"\x80" or blob[:4] == b"PK\x03\x04"):
        raise CheckpointError(
            f"{weights_path}: looks like a pickle/torch.save file; only safetensors is read"
        )
    digest = hashlib.sha256(blob).hexdigest()
    if digest != meta["weights_sha256"]:
        raise CheckpointError(
            f"{weights_path}: SHA-256 {digest[:12]}... does not match meta.json "
            f"({str(meta['weights_sha256'])[:12]}...): file corrupt, truncated or replaced"
        )
    try:
        return _safetensors_load(blob)
    except Exception as e:  # safetensors raises its own error types for a damaged header
        raise CheckpointError(f"{weights_path}: not a readable safetensors file: {e}") from e


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    # Makes the renames durable; directories cannot be opened for fsync on Windows.
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
