"""Safe-RL learner: SAC task policy, safety critic, recovery policy, replay, checkpoints;
SAC-Lagrangian with PID multipliers (`learner.lagrangian`), built by `make_agent`.

Pure torch + NumPy (no Ray, no MuJoCo): rollout actors import it for inference, the learner
actor for training. Actions are normalised to [-1, 1]^act_dim; the env maps them to units.
"""

from learner.agent import ACTING_MODULES, Agent
from learner.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from learner.config import AgentConfig
from learner.lagrangian import LagrangianAgent, make_agent
from learner.multi import MultiSeedAgent
from learner.networks import ObsView, QNetwork, SafetyCritic, TanhGaussianPolicy, stacked_mlp
from learner.replay import (
    CostReplay,
    RiskReplay,
    TaskReplay,
    make_replays,
    row_layout,
    split_transition,
)
from learner.stacked import RISK_KEYS, TASK_KEYS, StackedLearner

__all__ = [
    "ACTING_MODULES",
    "FORMAT_VERSION",
    "RISK_KEYS",
    "TASK_KEYS",
    "Agent",
    "AgentConfig",
    "CheckpointError",
    "CostReplay",
    "LagrangianAgent",
    "MultiSeedAgent",
    "ObsView",
    "QNetwork",
    "RiskReplay",
    "SafetyCritic",
    "StackedLearner",
    "TanhGaussianPolicy",
    "TaskReplay",
    "load_checkpoint",
    "make_agent",
    "make_replays",
    "row_layout",
    "save_checkpoint",
    "split_transition",
    "stacked_mlp",
]
