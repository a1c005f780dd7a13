"""The offline dataset on disk: `save` (atomic: a hidden sibling directory renamed into place
when complete), `verify` (without reading the arrays) and `read` of the Minari directory
(the layout is in `offline_data.dataset`)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import maze
from maze.config import ExperimentConfig
from offline_data.behaviour import BehaviourParams
from offline_data.labels import REPORTED_CONFIGS, table_summary
from offline_data.schema import (
    BLOCK,
    COLUMNS,
    DATASET_ID,
    ENV_KWARGS,
    FORMAT,
    FORMAT_VERSION,
    INFO_COLUMNS,
    METADATA,
    MINARI_DATA_FORMAT,
    DatasetError,
    check_table,
)

#: Placeholder of each info column in Minari's reset row (row 0 of an episode's infos).
_RESET_ROW = {"bool": False, "int8": 0, "int32": 0, "float64": float("nan")}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def _metadata_digest(metadata: dict[str, Any]) -> str:
    """sha256 of the metadata without the digest itself."""
    meta = dict(metadata)
    block = dict(meta.get(BLOCK, {}))
    block.pop("metadata_sha256", None)
    meta[BLOCK] = block
    return hashlib.sha256(_canonical(meta)).hexdigest()


def _data_files(root: Path) -> list[str]:
    """Every file below ``root`` except the top metadata, as sorted POSIX relative paths."""
    return sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.relative_to(root).as_posix() != METADATA
    )


def verify(path: str | os.PathLike) -> dict[str, Any]:
    """Check a dataset directory without reading its arrays; returns its metadata.

    Raises :class:`DatasetError` for anything but a complete, unmodified dataset.
    """
    root = Path(path)
    if not root.exists():
        raise DatasetError(root, "no such file or directory")
    if not root.is_dir():
        raise DatasetError(
            root,
            "is a file, not a dataset directory (expected a directory "
            "written by 'passive-rl offline collect')",
        )
    meta_path = root / METADATA
    if not meta_path.is_file():
        raise DatasetError(root, f"no {METADATA}: not an offline dataset (or an unfinished one)")
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(
            root, f"{METADATA} is not valid JSON (truncated or corrupted): {exc}"
        ) from None
    block = metadata.get(BLOCK) if isinstance(metadata, dict) else None
    if not isinstance(block, dict) or block.get("format") != FORMAT:
        raise DatasetError(
            root,
            f"not a {FORMAT} dataset: {METADATA} has no {BLOCK!r} block "
            f"with format {FORMAT!r} (a foreign directory?)",
        )
    version = block.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise DatasetError(
            root,
            f"format version {version!r} is not supported by this reader "
            f"(versions 1..{FORMAT_VERSION})",
        )
    if block.get("metadata_sha256") != _metadata_digest(metadata):
        raise DatasetError(
            root,
            f"{METADATA} was modified after the dataset was written (metadata checksum mismatch)",
        )
    files = block.get("files")
    if not isinstance(files, dict):
        raise DatasetError(root, f"{METADATA} lists no data files")
    for rel, expect in files.items():
        f = root / rel
        if not f.is_file():
            raise DatasetError(root, f"data file {rel} is missing")
        size = f.stat().st_size
        if size != expect["bytes"]:
            raise DatasetError(
                root,
                f"data file {rel} is truncated or changed: {size} bytes, "
                f"expected {expect['bytes']}",
            )
        if _sha256(f) != expect["sha256"]:
            raise DatasetError(root, f"data file {rel} is corrupted (sha256 mismatch)")
    unexpected = sorted(set(_data_files(root)) - set(files))
    if unexpected:
        raise DatasetError(
            root, f"unexpected files that the dataset was not written with: {unexpected[:5]}"
        )
    return metadata


def _package_version() -> str:
    try:
        return importlib.metadata.version("passive-rl")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _env_spec() -> gym.envs.registration.EnvSpec:
    return dataclasses.replace(gym.spec(maze.ENV_ID), kwargs=dict(ENV_KWARGS))


def _relabel_check(arrays: dict[str, np.ndarray], collection: ExperimentConfig) -> dict[str, Any]:
    """Re-integrate the collection tank from the per-step summaries and compare with what the env
    itself measured: the evidence that the budget labels of other configs are right."""
    from offline_data.labels import budget_violations

    viol, energy = budget_violations(
        arrays["episode"],
        arrays["tank_net"],
        arrays["tank_peak"],
        arrays["tank_trough"],
        arrays["tank_drawdown"],
        collection.tank.e_up,
        collection.tank.e_low,
    )
    flow = arrays["flow_min"] < collection.tank.edot_low
    return {
        "budget_label_mismatches": int((viol != arrays["cost_tank"]).sum()),
        "flow_label_mismatches": int((flow != arrays["cost_flow"]).sum()),
        "tank_energy_max_abs_error": float(np.max(np.abs(energy - arrays["tank_energy"]))),
    }


def _block(
    arrays: dict[str, np.ndarray], collection: dict[str, Any], behaviour: BehaviourParams
) -> dict[str, Any]:
    import minari
    import mujoco

    cfg = ExperimentConfig.parse(ENV_KWARGS["config"])
    spec = gym.spec(maze.ENV_ID)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "package_version": _package_version(),
        "versions": {
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "gymnasium": gym.__version__,
            "minari": minari.__version__,
        },
        "env": {
            "id": maze.ENV_ID,
            "version": spec.version,
            "kwargs": dict(ENV_KWARGS),
            "trace": True,
            "dt": 0.001,
        },
        "collection_config": cfg.to_dict(),
        "thresholds": {
            "force_limit": cfg.force_limit,
            "e_up": cfg.tank.e_up,
            "e_low": cfg.tank.e_low,
            "edot_low": cfg.tank.edot_low,
            "note": "cost_tank and cost_flow are measured against this tank",
        },
        "served_configs": {
            "rule": (
                "labels for any config that enforces force with force_limit <= "
                f"{cfg.force_limit} N, any E_up > E_low >= 0 and Edot_low <= 0: "
                "agnostic, eb<B>, eb<B>-ef<F>; training with the tank off or in monitor "
                "mode (not filter); not the self-adaptive tanks ad<B>, ad<B>-ef<F> (their "
                "limits follow each trajectory's contact forces)"
            ),
            "tank_modes": ["off", "monitor"],
            "max_force_limit": cfg.force_limit,
            "adaptive": False,
            "reported": list(REPORTED_CONFIGS),
        },
        "collection": dict(collection),
        "behaviour": {
            "policy": "offline_data.behaviour.BehaviourPolicy",
            "params": behaviour.to_dict(),
        },
        "counts": table_summary(arrays, REPORTED_CONFIGS, cfg),
        "relabel_check": _relabel_check(arrays, cfg),
        "columns": {
            name: {"dtype": d, "shape": list(s), "unit": u, "doc": doc}
            for name, (d, s, u, doc) in COLUMNS.items()
        },
    }


def _episode_buffers(arrays: dict[str, np.ndarray]) -> tuple[list[Any], list[dict[str, Any]]]:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    ep = arrays["episode"]
    bounds = np.flatnonzero(np.diff(ep)) + 1
    starts = np.concatenate(([0], bounds))
    ends = np.concatenate((bounds, [len(ep)]))
    buffers, episode_meta = [], []
    for e, (a, b) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        infos = {}
        for name, (dtype, _, _, _) in INFO_COLUMNS.items():
            # Lists, not 1-D arrays: Minari 0.5.4 cannot decode 1-D arrays in infos.
            infos[name] = [_RESET_ROW[dtype], *arrays[name][a:b].tolist()]
        buffers.append(
            EpisodeBuffer(
                id=e,
                seed=int(arrays["episode_seed"][a]),
                observations=np.concatenate((arrays["obs"][a:b], arrays["next_obs"][b - 1 : b])),
                actions=arrays["action"][a:b],
                rewards=arrays["reward"][a:b],
                terminations=arrays["terminal"][a:b],
                truncations=arrays["truncated"][a:b],
                infos=infos,
            )
        )
        start = np.asarray(arrays["episode_start"][a], dtype=np.float64)
        episode_meta.append(
            {
                "worker": int(arrays["worker"][a]),
                # JSON has no NaN: a start in the task's region is stored as no start.
                "start": None if np.isnan(start).any() else start.tolist(),
            }
        )
    return buffers, episode_meta


def _write(
    arrays: dict[str, np.ndarray], root: Path, block: dict[str, Any], dataset_id: str
) -> None:
    """Write the complete dataset into the (empty, temporary) directory ``root``."""
    import minari
    from minari.dataset.minari_storage import MinariStorage

    spec = _env_spec()
    env = gym.make(spec)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    storage = MinariStorage.new(
        root,
        observation_space=obs_space,
        action_space=act_space,
        env_spec=spec,
        data_format=MINARI_DATA_FORMAT,
        jpeg_encoding=False,
    )
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "algorithm_name": "behaviour mixture (random moves, wall pushes, stiffness jumps)",
            "description": (
                "Offline tuples of PassiveMaze-v0 with force, energy-budget and "
                "energy-flow constraint labels for every experiment configuration; "
                "see the passive_rl block."
            ),
            "requirements": [f"passive-rl=={_package_version()}"],
        }
    )
    # Minari recomputes dataset_size by walking the directory after every episode (quadratic);
    # an instance override skips that, and the size is computed once below.
    storage.get_size = lambda: 0.0  # type: ignore[method-assign]
    buffers, episode_meta = _episode_buffers(arrays)
    _write_episodes(storage, buffers, episode_meta)
    del storage.get_size
    storage.update_metadata({"dataset_size": storage.get_size()})
    n = len(arrays["reward"])
    if storage.total_steps != n or storage.total_episodes != len(buffers):
        raise RuntimeError(
            f"Minari wrote {storage.total_steps} steps in "
            f"{storage.total_episodes} episodes, expected {n} in {len(buffers)}"
        )
    # Seal: checksums of every data file, then of the metadata.
    block = dict(block)
    block["files"] = {
        rel: {"bytes": (root / rel).stat().st_size, "sha256": _sha256(root / rel)}
        for rel in _data_files(root)
    }
    storage.update_metadata({BLOCK: block})
    metadata = json.loads((root / METADATA).read_text(encoding="utf-8"))
    block["metadata_sha256"] = _metadata_digest(metadata)
    storage.update_metadata({BLOCK: block})


def _write_episodes(storage: Any, buffers: list[Any], episode_meta: list[dict[str, Any]]) -> None:
    storage.update_episodes(buffers)
    storage.update_episode_metadata(episode_meta, range(len(buffers)))


def _fsync_tree(root: Path) -> None:
    """Flush the files and directories to disk before the rename makes them visible."""
    for p in sorted(root.rglob("*"), reverse=True):
        flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if p.is_dir() else 0)
        fd = os.open(p, flags)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can fsync a directory
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save(
    arrays: dict[str, np.ndarray],
    out: str | os.PathLike,
    *,
    collection: dict[str, Any],
    behaviour: BehaviourParams,
    overwrite: bool = False,
    dataset_id: str = DATASET_ID,
) -> Path:
    """Write a transition table (:data:`COLUMNS`) as a dataset directory at ``out``, atomically.

    ``collection`` (seed, workers, ...) and ``behaviour`` go into the metadata. The data is
    written into a hidden temporary directory beside ``out`` and renamed to ``out`` when complete;
    on any error the temporary directory is removed and nothing appears at ``out``. An existing
    ``out`` is an error unless ``overwrite``.
    """
    out = Path(out).absolute()  # Minari joins relative paths twice
    check_table(arrays)
    if out.exists() and not overwrite:
        raise DatasetError(out, "already exists; choose another path or overwrite it")
    parent = out.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{out.name}.partial-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    old = None
    try:
        _write(arrays, tmp, _block(arrays, collection, behaviour), dataset_id)
        _fsync_tree(tmp)
        if out.exists():  # overwrite: move the old one aside first, a directory cannot be
            old = parent / f".{out.name}.old-{uuid.uuid4().hex[:12]}"  # replaced by rename
            os.replace(out, old)
        os.replace(tmp, out)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.replace(old, out)  # put the previous dataset back
            old = None
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out


def read(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Verify and read a dataset: its metadata and its transition table (:data:`COLUMNS`);
    raises :class:`DatasetError` for anything else."""
    import minari

    root = Path(path)
    metadata = verify(root)
    try:
        data = minari.MinariDataset(root)
        episodes = list(data.iterate_episodes())
        episode_meta = list(data.storage.get_episode_metadata(range(data.total_episodes)))
    except Exception as exc:  # checksums passed, so this is a writer/reader mismatch
        raise DatasetError(root, f"Minari cannot read the data: {exc}") from exc
    arrays = _table(root, episodes, episode_meta)
    try:
        n = check_table(arrays)
    except ValueError as exc:
        raise DatasetError(root, f"inconsistent data: {exc}") from None
    counts = metadata[BLOCK].get("counts", {})
    if counts.get("transitions") != n or counts.get("episodes") != len(episodes):
        raise DatasetError(
            root,
            f"holds {n} transitions in {len(episodes)} episodes, the "
            f"metadata says {counts.get('transitions')} in "
            f"{counts.get('episodes')}",
        )
    return metadata, arrays


def _table(
    root: Path, episodes: list[Any], episode_meta: list[dict[str, Any]]
) -> dict[str, np.ndarray]:
    """The transition table of Minari's episodes and their metadata (DatasetError for a
    malformed episode)."""
    cols: dict[str, list[np.ndarray]] = {name: [] for name in COLUMNS}
    for e, (ep, em) in enumerate(zip(episodes, episode_meta, strict=True)):
        n = len(ep.rewards)
        if (
            ep.id != e
            or em.get("id") != e
            or len(ep.observations) != n + 1
            or not isinstance(em.get("seed"), int)
            or not isinstance(em.get("worker"), int)
        ):
            raise DatasetError(
                root,
                f"episode {e} is malformed (id {ep.id}, {n} steps, "
                f"{len(ep.observations)} observations, metadata {em})",
            )
        cols["obs"].append(ep.observations[:-1])
        cols["next_obs"].append(ep.observations[1:])
        cols["action"].append(ep.actions)
        cols["reward"].append(ep.rewards)
        cols["terminal"].append(ep.terminations)
        cols["truncated"].append(ep.truncations)
        cols["episode"].append(np.full(n, e))
        cols["episode_seed"].append(np.full(n, em["seed"]))
        cols["worker"].append(np.full(n, em["worker"]))
        start = em.get("start")  # absent in data written before path starts
        cols["episode_start"].append(
            np.tile(np.asarray(start if start is not None else [np.nan] * 3, dtype=float), (n, 1))
        )
        for name in INFO_COLUMNS:
            if name not in ep.infos:
                raise DatasetError(root, f"episode {e} has no info column {name!r}")
            cols[name].append(np.asarray(ep.infos[name])[1:])  # row 0 belongs to reset()
    return {
        name: np.concatenate(parts).astype(COLUMNS[name][0], copy=False)
        for name, parts in cols.items()
    }
