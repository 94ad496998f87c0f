"""Training utilities: the optimizer and the per-iteration lr / momentum schedules.

`build_optimizer(model, cfg.OPTIMIZATION)` and `build_scheduler(optimizer, ...)` follow
OpenPCDet's `train_utils.optimization`; `step_schedulers(lr_scheduler, lr_warmup_scheduler, it)`
is the one call a training loop makes per iteration (see `optimization`'s module docstring).
"""

from .optimization import (
    OPTIMIZATION_KEYS,
    OPTIMIZERS,
    CosineAnnealing,
    CosineWarmup,
    IterationScheduler,
    OneCycle,
    StepDecay,
    build_optimizer,
    build_scheduler,
    check_optimization_cfg,
    step_schedulers,
)

__all__ = [
    "OPTIMIZATION_KEYS",
    "OPTIMIZERS",
    "CosineAnnealing",
    "CosineWarmup",
    "IterationScheduler",
    "OneCycle",
    "StepDecay",
    "build_optimizer",
    "build_scheduler",
    "check_optimization_cfg",
    "step_schedulers",
]
