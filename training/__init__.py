"""Training as a library: one config, one entry point.

::

    from training import TrainConfig, train

    result = train(TrainConfig(config="eb8", seed=0, env_steps=20_000, out="runs/eb8-s0"))
    print(result.summary())

`sweep(SweepConfig(...))` runs many of them; `ray_session()` is how every command starts or
joins Ray. Heavy imports (torch, Ray, MuJoCo) happen only when a run starts.
"""

from training.config import TrainConfig
from training.session import RaySession, ray_session

__all__ = [
    "RaySession",
    "SweepConfig",
    "TrainConfig",
    "TrainResult",
    "ray_session",
    "sweep",
    "train",
]


def __getattr__(name: str):  # lazy: `import training` stays light for --help
    if name in ("train", "TrainResult"):
        from training import trainer

        return getattr(trainer, name)
    if name in ("sweep", "SweepConfig", "SweepResult"):
        from training import sweeps as sweep_module

        return getattr(sweep_module, name)
    raise AttributeError(f"module 'training' has no attribute {name!r}")
