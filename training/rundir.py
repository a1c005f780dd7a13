"""The run directory of one training run, its only on-disk format.

::

    OUT/
      metrics.jsonl          one JSON line per finished episode (kind "episode") and per
                             evaluation (kind "eval")
      training.rrd           the Rerun recording (training.resume<K>.rrd after a resume)
      offline/               offline data collected for the pre-training (pretrain_data auto)
      trial.json             a sweep's marker of a finished trial
      checkpoint/            replaced atomically as a whole
        weights.safetensors  agent (learner.save_checkpoint)
        meta.json            config, spaces, counters, run settings ("extra")
        task_replay.npz      replay buffers (NumPy, no pickle)
        risk_replay.npz
        actors.npz           every rollout actor's stream position, keys "<actor>.<key>"
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CHECKPOINT_DIR = "checkpoint"
METRICS_FILE = "metrics.jsonl"
#: The TensorBoard event files of the metrics (`training.tensorboard`).
TENSORBOARD_DIR = "tensorboard"
MARKER_FILE = "trial.json"
OFFLINE_DIR = "offline"
REPLAY_FILES = {"task_replay": "task_replay.npz", "risk_replay": "risk_replay.npz"}
ACTORS_FILE = "actors.npz"


@dataclass(frozen=True)
class ResumePoint:
    """What a checkpoint says about the run it continues."""

    dir: Path  # the checkpoint directory
    meta: dict[str, Any]  # its meta.json
    run: dict[str, Any]  # meta["extra"]["run"]: the run's own settings
    counters: dict[str, Any]  # meta["extra"]["counters"]


class RunDir:
    """Paths and readers/writers of a run directory (nothing is created until written)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT_DIR

    @property
    def metrics(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def tensorboard(self) -> Path:
        return self.path / TENSORBOARD_DIR

    @property
    def offline(self) -> Path:
        return self.path / OFFLINE_DIR

    @property
    def marker(self) -> Path:
        return self.path / MARKER_FILE

    def recording(self, resumes: int) -> Path:
        """The Rerun recording of the run's `resumes`-th session (0: the first)."""
        return self.path / (f"training.resume{resumes}.rrd" if resumes else "training.rrd")

    def has_checkpoint(self) -> bool:
        return (self.checkpoint / "meta.json").is_file()

    # -- reading ---------------------------------------------------------------------------

    def read_meta(self) -> dict[str, Any]:
        """The checkpoint's meta.json; ValueError when missing or unreadable."""
        path = self.checkpoint / "meta.json"
        if not path.is_file():
            raise ValueError(f"{self.path}: no checkpoint ({path} is missing)")
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
            meta["extra"]["run"], meta["extra"]["counters"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{self.path}: unreadable checkpoint metadata: {e}") from e
        return meta

    def resume_point(self, config_name: str) -> ResumePoint:
        """The checkpoint to continue, checked against the config it must have been trained
        with and for its replay files. ValueError otherwise."""
        meta = self.read_meta()
        run, counters = meta["extra"]["run"], meta["extra"]["counters"]
        if run.get("env_config") != config_name:
            raise ValueError(
                f"--resume {self.path}: the run was trained with --config "
                f"{run.get('env_config')!r}, not {config_name!r}"
            )
        for f in REPLAY_FILES.values():
            if not (self.checkpoint / f).is_file():
                raise ValueError(
                    f"--resume {self.path}: replay file {self.checkpoint / f} is missing"
                )
        return ResumePoint(self.checkpoint, meta, run, counters)

    def load_replays(self) -> dict[str, dict[str, np.ndarray]]:
        """The replay state dicts saved next to the checkpoint (no pickle)."""
        return load_replays(self.checkpoint)

    def load_actor_states(self, n_actors: int) -> list[dict[str, np.ndarray]] | None:
        """The rollout actors' stream positions, when the checkpoint holds `n_actors` of them."""
        path = self.checkpoint / ACTORS_FILE
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
        states: dict[int, dict[str, np.ndarray]] = {}
        for key, v in flat.items():
            i, _, name = key.partition(".")
            states.setdefault(int(i), {})[name] = v
        if sorted(states) != list(range(n_actors)):
            return None
        return [states[i] for i in range(n_actors)]

    # -- writing ---------------------------------------------------------------------------

    def trim_metrics(self, counters: dict[str, Any]) -> int:
        """Drop the metrics rows written after the checkpoint whose ``counters`` a resume
        continues from (a run killed without its final checkpoint wrote them; kept, they would
        repeat episode numbers). Episode rows beyond ``counters["episodes"]``, evaluation and
        train rows beyond ``counters["updates"]`` and a torn last line go; rewritten
        atomically. Returns how many rows were dropped."""
        if not self.metrics.exists():
            return 0
        episodes, updates = int(counters["episodes"]), int(counters["updates"])
        kept, dropped = [], 0
        with open(self.metrics, encoding="utf-8") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    dropped += 1  # a line cut by the kill
                    continue
                late = (row.get("kind") == "episode" and int(row["episode"]) > episodes) or (
                    row.get("kind") in ("eval", "train") and int(row["updates"]) > updates
                )
                if late:
                    dropped += 1
                else:
                    kept.append(line if line.endswith("\n") else line + "\n")
        if dropped:
            tmp = self.metrics.with_name(self.metrics.name + ".tmp")
            tmp.write_text("".join(kept), encoding="utf-8")
            os.replace(tmp, self.metrics)
        return dropped

    def save_checkpoint(
        self,
        state: dict[str, Any],
        extra: dict[str, Any],
        actor_states: list[dict[str, np.ndarray] | None] | None = None,
    ) -> Path:
        """The learner's state (`LearnerActor.state()`), replays and, where every actor gave
        one, the actors' stream positions, as OUT/checkpoint, replaced atomically."""
        from learner import AgentConfig, make_agent, save_checkpoint

        cfg = AgentConfig.from_dict({**state["config"], "device": "cpu"})
        agent = make_agent(cfg)  # recovery-rl or sac-lag, as the config names
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a CUDA learner's RNG state cannot move to CPU
            agent.load_state_dict(state["agent"])
        arrays = {name: state[key] for key, name in REPLAY_FILES.items()}
        if actor_states and all(a is not None for a in actor_states):
            arrays[ACTORS_FILE] = {
                f"{i}.{k}": v for i, a in enumerate(actor_states) for k, v in a.items()
            }
        return save_checkpoint(self.checkpoint, agent, extra_meta=extra, arrays=arrays)

    def write_marker(self, record: dict[str, Any]) -> None:
        write_json_atomic(self.marker, record)


def load_replays(ckpt: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """The replay state dicts saved in a run checkpoint directory (no pickle)."""
    out = {}
    for key, name in REPLAY_FILES.items():
        with np.load(Path(ckpt) / name, allow_pickle=False) as z:
            out[key] = {k: z[k] for k in z.files}
    return out


def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({e})") from e


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
