"""Optimizer and per-iteration learning-rate schedules from OpenPCDet's `OPTIMIZATION` keys.

Call contract (a training loop, OpenPCDet's `train_utils.train_one_epoch` order):

    check_optimization_cfg(cfg.OPTIMIZATION, where=cfg_file)   # optional: the builders call it too
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    it = 0                                                     # on resume: the checkpoint's `it`
    # on resume: model.load_state_dict(...); optimizer.load_state_dict(ckpt["optimizer_state"])
    lr_scheduler, lr_warmup_scheduler = build_scheduler(
        optimizer, total_iters_each_epoch=len(train_loader), total_epochs=num_epochs,
        last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
    for it in range(it, num_epochs * len(train_loader)):
        step_schedulers(lr_scheduler, lr_warmup_scheduler, it)   # BEFORE optimizer.step()
        ...; loss.backward(); clip_grad_norm_(params, GRAD_NORM_CLIP); optimizer.step()

Every schedule is a pure function of the iteration index `it` handed to `step(it)` (OpenPCDet's
`OneCycle.step(step)` semantics, also for the step decay and the warm-up, which OpenPCDet drives
through torch's `LambdaLR.step(epoch)`). So resuming at iteration k is: rebuild the optimizer,
load its state_dict, rebuild the schedulers, and keep calling `step_schedulers(..., it)` for
it = k, k+1, ...; the lr and momentum written before each optimizer step are the ones an
uninterrupted run writes, bit for bit. Nothing of the schedulers needs to be checkpointed;
`last_epoch` only chooses the values written at build time (placeholders until the first step).

What `adam_onecycle` reproduces. OpenPCDet wraps `Adam(betas=BETAS or (0.9, 0.99))` in fastai's
`OptimWrapper(true_wd=True, bn_wd=True)`: before each Adam step (which runs with weight_decay 0)
every parameter, BatchNorm ones included, is multiplied by `1 - lr * WEIGHT_DECAY`, and the
schedule writes beta1 as the momentum. That is exactly `torch.optim.AdamW(lr, betas,
weight_decay=WEIGHT_DECAY)` (decay `p *= 1 - lr * wd`, then the Adam update, with the bias
correction read from the current beta1), so pcdet_ev builds a plain AdamW with one param group:
its state_dict is a standard torch one. Differences, all deliberate:
  * a parameter whose `.grad` is None in a step (unused in that forward) is not decayed by AdamW;
    OpenPCDet decays it anyway;
  * OpenPCDet optimizes only parameters of leaf modules (a parameter registered directly on a
    module that has children is silently left out); pcdet_ev optimizes `model.parameters()`;
  * OpenPCDet's two param groups (non-BN, BN) become one, so an OpenPCDet adam_onecycle
    optimizer_state does not load here (its Adam moments are per group and leaf order anyway).
Other differences from OpenPCDet: LR_WARMUP True crashes there (`len(int)`) and works here; the
warm-up hands over to the main schedule at iteration `WARMUP_EPOCH * total_iters_each_epoch`
(OpenPCDet switches at the next epoch boundary, the same for an integer WARMUP_EPOCH); a step
index past the end of a one-cycle / cosine-anneal schedule holds the final values (OpenPCDet's
cosine would rise again); and a key that would be silently ignored in a way the user cannot
expect (LR_WARMUP True with a one-cycle schedule, BETAS with adam/sgd, WARMUP_ITER with anything
but adam_cosineanneal) is a ConfigError. MOMENTUM, MOMS, PCT_START, DIV_FACTOR, DECAY_STEP_LIST,
LR_DECAY and LR_CLIP are accepted with any optimizer, as every OpenPCDet config carries them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from ..config import values
from ..config.errors import ConfigError
from ..config.keys import OPTIONAL, REQUIRED, Key, read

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

OPTIMIZERS: Tuple[str, ...] = ("adam", "adam_cosineanneal", "adam_onecycle", "sgd")
_ONE_CYCLE_FAMILY = ("adam_cosineanneal", "adam_onecycle")

_ONE_CYCLE = "adam_onecycle, adam_cosineanneal"
_STEP = "adam, sgd"
OPTIMIZATION_KEYS: Dict[str, Key] = {
    "BATCH_SIZE_PER_GPU": Key(
        "int >= 1",
        OPTIONAL,
        "read by the training tool: samples per device per iteration",
        "none (tools/train.py requires it, tools/test.py uses 1)",
    ),
    "NUM_EPOCHS": Key(
        "int >= 1",
        OPTIONAL,
        "read by the training tool: epochs (total_epochs of build_scheduler)",
        "none (tools/train.py requires it unless --epochs)",
    ),
    "OPTIMIZER": Key("str", REQUIRED, f"one of {', '.join(OPTIMIZERS)}"),
    "LR": Key(
        "number > 0",
        REQUIRED,
        f"base lr ({_STEP}), peak lr (adam_onecycle, adam_cosineanneal)",
    ),
    "WEIGHT_DECAY": Key(
        "number >= 0",
        REQUIRED,
        f"L2 in the gradient ({_STEP}), decoupled p *= 1 - lr * wd on every parameter incl. "
        f"BatchNorm ({_ONE_CYCLE})",
    ),
    "MOMENTUM": Key(
        "number in [0, 1)", OPTIONAL, "sgd momentum (required for sgd; others ignore it)"
    ),
    "BETAS": Key(
        "2 numbers in [0, 1)",
        (0.9, 0.99),
        "Adam betas of adam_onecycle and adam_cosineanneal, whose beta1 the schedule then "
        "overwrites with MOMS (so only beta2 acts)",
    ),
    "MOMS": Key(
        "2 numbers in [0, 1)",
        OPTIONAL,
        "beta1 cosine-annealed MOMS[0] -> MOMS[1] over the first PCT_START of the steps and "
        f"back, e.g. [0.95, 0.85] (required by {_ONE_CYCLE})",
    ),
    "PCT_START": Key(
        "number in (0, 1)",
        OPTIONAL,
        "fraction of the steps spent rising to the peak lr (adam_onecycle) or lowering the "
        f"momentum ({_ONE_CYCLE}; required by both)",
    ),
    "DIV_FACTOR": Key(
        "number > 0",
        OPTIONAL,
        "one-cycle start lr = LR / DIV_FACTOR, end lr = LR / DIV_FACTOR / 1e4 (adam_onecycle, "
        f"required); warm-up start lr = LR / DIV_FACTOR ({_STEP} with LR_WARMUP)",
    ),
    "DECAY_STEP_LIST": Key(
        "list of number >= 0",
        OPTIONAL,
        f"epochs at which lr *= LR_DECAY ({_STEP}, required)",
    ),
    "LR_DECAY": Key("number > 0", OPTIONAL, f"step-decay factor ({_STEP}, required)"),
    "LR_CLIP": Key("number >= 0", OPTIONAL, f"floor of the step-decayed lr ({_STEP}, required)"),
    "LR_WARMUP": Key(
        "bool",
        False,
        f"cosine warm-up LR / DIV_FACTOR -> LR over WARMUP_EPOCH epochs before the step decay "
        f"({_STEP}; true is an error with the one-cycle optimizers)",
    ),
    "WARMUP_EPOCH": Key(
        "number >= 0 (> 0 with LR_WARMUP)", OPTIONAL, "warm-up length in epochs (LR_WARMUP)"
    ),
    "WARMUP_ITER": Key(
        "int >= 0",
        OPTIONAL,
        "linear warm-up iterations LR / 3 -> LR (adam_cosineanneal only, required)",
    ),
    "GRAD_NORM_CLIP": Key(
        "number > 0",
        None,
        "read by the training loop: clip_grad_norm_ max norm",
        "no clipping",
    ),
    "LOSS_SCALE_FP16": Key(
        "number > 0", OPTIONAL, "OpenPCDet's AMP loss scale; accepted, not read (fp32 training)"
    ),
    "USE_AMP": Key(
        "bool", OPTIONAL, "OpenPCDet's mixed-precision switch; accepted, not read (fp32 training)"
    ),
}

# Keys each OPTIMIZER reads; OpenPCDet fails with an AttributeError when one is missing.
_REQUIRED: Dict[str, Tuple[str, ...]] = {
    "adam": ("LR", "WEIGHT_DECAY", "DECAY_STEP_LIST", "LR_DECAY", "LR_CLIP"),
    "sgd": ("LR", "WEIGHT_DECAY", "MOMENTUM", "DECAY_STEP_LIST", "LR_DECAY", "LR_CLIP"),
    "adam_onecycle": ("LR", "WEIGHT_DECAY", "MOMS", "PCT_START", "DIV_FACTOR"),
    "adam_cosineanneal": ("LR", "WEIGHT_DECAY", "MOMS", "PCT_START", "WARMUP_ITER"),
}


def _count(low: int) -> Callable[[Any, str], Any]:
    return lambda v, path: values.integer(v, path, low=low)


def _positive(v: Any, path: str) -> Any:
    return values.number(v, path, low=0, low_open=True)


def _non_negative(v: Any, path: str) -> Any:
    return values.number(v, path, low=0)


def _pair(example: str) -> Callable[[Any, str], Any]:
    expected = f"2 numbers in [0, 1), e.g. {example}"
    return lambda v, path: values.number_list(
        v, path, length=2, low=0, high=1, high_open=True, expected=expected
    )


# key -> its check (a pcdet_ev.config.values read: ConfigError `<path>: expected ...`); run for
# every key present, whatever the OPTIMIZER (OPTIMIZER itself is checked against OPTIMIZERS).
_VALUE_RULES: Dict[str, Callable[[Any, str], Any]] = {
    "BATCH_SIZE_PER_GPU": _count(1),
    "NUM_EPOCHS": _count(1),
    "LR": _positive,
    "WEIGHT_DECAY": _non_negative,
    "MOMENTUM": lambda v, path: values.number(v, path, low=0, high=1, high_open=True),
    "BETAS": _pair("[0.9, 0.99]"),
    "MOMS": _pair("[0.95, 0.85]"),
    "PCT_START": lambda v, path: values.number(
        v, path, low=0, high=1, low_open=True, high_open=True
    ),
    "DIV_FACTOR": _positive,
    "DECAY_STEP_LIST": lambda v, path: values.number_list(
        v, path, low=0, expected="a list of epochs (numbers >= 0)"
    ),
    "LR_DECAY": _positive,
    "LR_CLIP": _non_negative,
    "LR_WARMUP": values.flag,
    "WARMUP_EPOCH": _non_negative,
    "WARMUP_ITER": _count(0),
    "GRAD_NORM_CLIP": _positive,
    "LOSS_SCALE_FP16": _positive,
    "USE_AMP": values.flag,
}


def check_optimization_cfg(optim_cfg: Mapping, where: str = "") -> None:
    """Raises a one-line ConfigError for an unknown key, OPTIMIZER, bad value or missing key.

    `where` (a config file name, or "") prefixes the message: `where: OPTIMIZATION: ...`.
    Keys read only by the training tool (BATCH_SIZE_PER_GPU, NUM_EPOCHS, GRAD_NORM_CLIP, ...) are
    checked when present but not required here.
    """
    prefix = f"{where}: OPTIMIZATION" if where else "OPTIMIZATION"
    if not isinstance(optim_cfg, Mapping):
        raise ConfigError(f"{prefix}: expected a mapping, got {type(optim_cfg).__name__}")
    values.check_keys(optim_cfg, OPTIMIZATION_KEYS, prefix)
    if "OPTIMIZER" not in optim_cfg:
        raise ConfigError(f"{prefix}: missing key 'OPTIMIZER' (one of {', '.join(OPTIMIZERS)})")
    name = optim_cfg["OPTIMIZER"]
    if name not in OPTIMIZERS:
        raise ConfigError(
            f"{prefix}.OPTIMIZER: unknown optimizer {name!r} (known: {', '.join(OPTIMIZERS)})"
        )
    for key, value in optim_cfg.items():
        if key in _VALUE_RULES:
            _VALUE_RULES[key](value, f"{prefix}.{key}")
    for key in _REQUIRED[name]:
        if key not in optim_cfg:
            raise ConfigError(f"{prefix}: missing key {key!r} (OPTIMIZER {name} reads it)")
    if read(optim_cfg, OPTIMIZATION_KEYS, "LR_WARMUP"):
        if name in _ONE_CYCLE_FAMILY:
            raise ConfigError(
                f"{prefix}.LR_WARMUP: true has no effect with OPTIMIZER {name} "
                "(its schedule warms up by itself); set it false"
            )
        for key in ("WARMUP_EPOCH", "DIV_FACTOR"):
            if key not in optim_cfg:
                raise ConfigError(f"{prefix}: missing key {key!r} (LR_WARMUP true reads it)")
        if optim_cfg["WARMUP_EPOCH"] <= 0:
            raise ConfigError(
                f"{prefix}.WARMUP_EPOCH: expected > 0 with LR_WARMUP true, "
                f"got {optim_cfg['WARMUP_EPOCH']!r}"
            )
    if "BETAS" in optim_cfg and name not in _ONE_CYCLE_FAMILY:
        raise ConfigError(
            f"{prefix}.BETAS: not read by OPTIMIZER {name} (only by {', '.join(_ONE_CYCLE_FAMILY)})"
        )
    if "WARMUP_ITER" in optim_cfg and name != "adam_cosineanneal":
        raise ConfigError(f"{prefix}.WARMUP_ITER: not read by OPTIMIZER {name}")


def build_optimizer(model: nn.Module, optim_cfg: Mapping) -> torch.optim.Optimizer:
    """A plain torch optimizer over `model.parameters()` (one param group) from OPTIMIZATION.

    adam: `Adam(lr=LR, weight_decay=WEIGHT_DECAY)`; sgd: `SGD(lr=LR, momentum=MOMENTUM,
    weight_decay=WEIGHT_DECAY)`; adam_onecycle / adam_cosineanneal: `AdamW(lr=LR, betas=BETAS or
    (0.9, 0.99), weight_decay=WEIGHT_DECAY)`, whose lr and beta1 the scheduler drives (see the
    module docstring for what of OpenPCDet's fastai wrapper this reproduces). Frozen parameters
    (requires_grad False, e.g. Ev3DOD's stage 1) are left out, so they carry no optimizer state.
    """
    check_optimization_cfg(optim_cfg)
    name = optim_cfg["OPTIMIZER"]
    lr = float(optim_cfg["LR"])
    weight_decay = float(optim_cfg["WEIGHT_DECAY"])
    params = [p for p in model.parameters() if p.requires_grad]
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    if name == "sgd":
        momentum = float(optim_cfg["MOMENTUM"])
        return torch.optim.SGD(params, lr=lr, momentum=momentum, weight_decay=weight_decay)
    betas = tuple(float(b) for b in read(optim_cfg, OPTIMIZATION_KEYS, "BETAS"))
    return torch.optim.AdamW(params, lr=lr, betas=betas, weight_decay=weight_decay)


def _annealing_cos(start: float, end: float, pct: float) -> float:
    """fastai's cosine from `start` (pct 0) to `end` (pct 1), in OpenPCDet's operation order."""
    return end + (start - end) / 2 * (math.cos(math.pi * pct) + 1)


class IterationScheduler:
    """Writes lr (and, for the one-cycle family, momentum) into every param group for `step(it)`.

    Subclasses define `values(it) -> (lr, momentum or None)`, a pure function of the iteration
    index. Momentum goes to beta1 of Adam-style groups (`betas`) or to SGD's `momentum`.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, drives_momentum: bool = False) -> None:
        self.optimizer = optimizer
        self.last_step = -1
        if drives_momentum:
            for group in optimizer.param_groups:
                if "betas" not in group and "momentum" not in group:
                    raise TypeError(
                        f"{type(self).__name__} drives momentum, but {type(optimizer).__name__} "
                        "has neither 'betas' nor 'momentum'"
                    )

    def values(self, step: int) -> Tuple[float, Optional[float]]:
        """The (lr, momentum or None) of iteration `step`."""
        raise NotImplementedError

    def step(self, step: int) -> None:
        """Writes the values of iteration `step` (>= 0); call before that iteration's update."""
        if not values.is_int(step) or step < 0:
            name = type(self).__name__
            raise ValueError(f"{name}.step: expected an iteration index >= 0, got {step!r}")
        lr, momentum = self.values(int(step))
        for group in self.optimizer.param_groups:
            group["lr"] = lr
            if momentum is None:
                continue
            if "betas" in group:
                group["betas"] = (momentum, group["betas"][1])
            else:
                group["momentum"] = momentum
        self.last_step = int(step)

    def get_last_lr(self) -> List[float]:
        """The lr of every param group, as torch's schedulers report it."""
        return [group["lr"] for group in self.optimizer.param_groups]

    def state_dict(self) -> Dict[str, int]:
        """Only the last step: the values are a function of it and of the config."""
        return {"last_step": self.last_step}

    def load_state_dict(self, state_dict: Mapping) -> None:
        """Restores `last_step` and writes its values into the optimizer."""
        last = int(state_dict["last_step"])
        if last >= 0:
            self.step(last)
        self.last_step = last


class StepDecay(IterationScheduler):
    """OpenPCDet's `LambdaLR(lr_lbmd)`: lr = LR * max(LR_DECAY ** n, LR_CLIP / LR), where n counts
    the `decay_iters` (DECAY_STEP_LIST epochs times iterations per epoch) already reached."""

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        lr: float,
        decay_iters: Sequence[float],
        lr_decay: float,
        lr_clip: float,
    ) -> None:
        super().__init__(optimizer)
        self.lr, self.lr_decay, self.lr_clip = lr, lr_decay, lr_clip
        self.decay_iters = list(decay_iters)

    def values(self, step: int) -> Tuple[float, Optional[float]]:
        decay = 1.0
        # Repeated multiplication, not LR_DECAY ** n, so the floats equal OpenPCDet's.
        for decay_iter in self.decay_iters:
            if step >= decay_iter:
                decay = decay * self.lr_decay
        return self.lr * max(decay, self.lr_clip / self.lr), None


class CosineWarmup(IterationScheduler):
    """OpenPCDet's `CosineWarmupLR`: eta_min -> lr along half a cosine over `warmup_iters`."""

    def __init__(
        self, optimizer: torch.optim.Optimizer, *, lr: float, warmup_iters: float, eta_min: float
    ) -> None:
        super().__init__(optimizer)
        self.lr, self.warmup_iters, self.eta_min = lr, warmup_iters, eta_min

    def values(self, step: int) -> Tuple[float, Optional[float]]:
        rise = 1 - math.cos(math.pi * step / self.warmup_iters)
        return self.eta_min + (self.lr - self.eta_min) * rise / 2, None


def _one_cycle_momentum(step: int, phase_end: int, total: int, moms: Sequence[float]) -> float:
    if step < phase_end:
        return _annealing_cos(moms[0], moms[1], step / phase_end)
    return _annealing_cos(moms[1], moms[0], (step - phase_end) / (total - phase_end))


class OneCycle(IterationScheduler):
    """OpenPCDet's / fastai's one-cycle over `total_steps` iterations.

    With p = int(total_steps * pct_start): lr rises lr_max / div_factor -> lr_max over [0, p) and
    falls to lr_max / div_factor / 1e4 over [p, total_steps]; beta1 goes moms[0] -> moms[1] ->
    moms[0]; all cosine (`_annealing_cos`). Steps past total_steps hold the final values.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        total_steps: int,
        lr_max: float,
        moms: Sequence[float],
        div_factor: float,
        pct_start: float,
    ) -> None:
        super().__init__(optimizer, drives_momentum=True)
        self.total_steps, self.lr_max, self.moms = total_steps, lr_max, tuple(moms)
        self.phase_end = _phase_end(total_steps, pct_start)
        self.low_lr = lr_max / div_factor

    def values(self, step: int) -> Tuple[float, Optional[float]]:
        step = min(step, self.total_steps)
        if step < self.phase_end:
            lr = _annealing_cos(self.low_lr, self.lr_max, step / self.phase_end)
        else:
            pct = (step - self.phase_end) / (self.total_steps - self.phase_end)
            lr = _annealing_cos(self.lr_max, self.low_lr / 1e4, pct)
        return lr, _one_cycle_momentum(step, self.phase_end, self.total_steps, self.moms)


class CosineAnnealing(IterationScheduler):
    """OpenPCDet's `CosineAnnealing` (adam_cosineanneal): lr rises linearly lr_max / 3 -> lr_max
    over `warmup_iter` iterations, then follows a cosine lr_max -> lr_max / 1000 in whole epochs
    (constant within an epoch); beta1 as in OneCycle."""

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        total_iters_each_epoch: int,
        total_epochs: int,
        lr_max: float,
        moms: Sequence[float],
        pct_start: float,
        warmup_iter: int,
    ) -> None:
        super().__init__(optimizer, drives_momentum=True)
        self.iters_each_epoch, self.total_epochs = total_iters_each_epoch, total_epochs
        self.total_steps = total_iters_each_epoch * total_epochs
        self.lr_max, self.moms, self.warmup_iter = lr_max, tuple(moms), warmup_iter
        self.phase_end = _phase_end(self.total_steps, pct_start)

    def values(self, step: int) -> Tuple[float, Optional[float]]:
        step = min(step, self.total_steps)
        if step < self.warmup_iter:
            # OpenPCDet's linear_warmup, constant 0.33333333 included.
            lr = self.lr_max * (1 - (1 - step / self.warmup_iter) * (1 - 0.33333333))
        else:
            epoch = step // self.iters_each_epoch
            lr = _annealing_cos(self.lr_max, self.lr_max * 0.001, epoch / self.total_epochs)
        return lr, _one_cycle_momentum(step, self.phase_end, self.total_steps, self.moms)


def _phase_end(total_steps: int, pct_start: float) -> int:
    phase_end = int(total_steps * pct_start)
    if phase_end < 1:
        # OpenPCDet fails here with a bare AssertionError.
        raise ConfigError(
            f"OPTIMIZATION.PCT_START: {pct_start} of {total_steps} steps is no step; "
            "train more iterations or raise PCT_START"
        )
    return phase_end


def build_scheduler(
    optimizer: torch.optim.Optimizer,
    total_iters_each_epoch: int,
    total_epochs: int,
    last_epoch: int,
    optim_cfg: Mapping,
) -> Tuple[IterationScheduler, Optional[CosineWarmup]]:
    """`(lr_scheduler, lr_warmup_scheduler or None)` as OpenPCDet's `build_scheduler` returns.

    adam_onecycle: OneCycle over total_iters_each_epoch * total_epochs steps; adam_cosineanneal:
    CosineAnnealing; adam / sgd: StepDecay, plus a CosineWarmup over WARMUP_EPOCH epochs when
    LR_WARMUP. Step both with `step_schedulers(lr_scheduler, lr_warmup_scheduler, it)` once per
    iteration. `last_epoch` (torch's meaning: the last finished epoch, -1 for none) only chooses
    the values written now, those of iteration (last_epoch + 1) * total_iters_each_epoch; the
    values that train are the ones each `step(it)` writes.
    """
    check_optimization_cfg(optim_cfg)
    for arg, value, low in (
        ("total_iters_each_epoch", total_iters_each_epoch, 1),
        ("total_epochs", total_epochs, 1),
        ("last_epoch", last_epoch, -1),
    ):
        if not values.is_int(value) or value < low:
            raise ValueError(f"build_scheduler: {arg} must be an integer >= {low}, got {value!r}")
    name = optim_cfg["OPTIMIZER"]
    lr = float(optim_cfg["LR"])
    warmup: Optional[CosineWarmup] = None
    if name == "adam_onecycle":
        scheduler: IterationScheduler = OneCycle(
            optimizer,
            total_steps=total_iters_each_epoch * total_epochs,
            lr_max=lr,
            moms=[float(m) for m in optim_cfg["MOMS"]],
            div_factor=float(optim_cfg["DIV_FACTOR"]),
            pct_start=float(optim_cfg["PCT_START"]),
        )
    elif name == "adam_cosineanneal":
        scheduler = CosineAnnealing(
            optimizer,
            total_iters_each_epoch=total_iters_each_epoch,
            total_epochs=total_epochs,
            lr_max=lr,
            moms=[float(m) for m in optim_cfg["MOMS"]],
            pct_start=float(optim_cfg["PCT_START"]),
            warmup_iter=int(optim_cfg["WARMUP_ITER"]),
        )
    else:
        scheduler = StepDecay(
            optimizer,
            lr=lr,
            decay_iters=[e * total_iters_each_epoch for e in optim_cfg["DECAY_STEP_LIST"]],
            lr_decay=float(optim_cfg["LR_DECAY"]),
            lr_clip=float(optim_cfg["LR_CLIP"]),
        )
        if read(optim_cfg, OPTIMIZATION_KEYS, "LR_WARMUP"):
            warmup = CosineWarmup(
                optimizer,
                lr=lr,
                warmup_iters=optim_cfg["WARMUP_EPOCH"] * total_iters_each_epoch,
                eta_min=lr / float(optim_cfg["DIV_FACTOR"]),
            )
    step_schedulers(scheduler, warmup, (last_epoch + 1) * total_iters_each_epoch)
    return scheduler, warmup


def step_schedulers(
    lr_scheduler: IterationScheduler, lr_warmup_scheduler: Optional[CosineWarmup], step: int
) -> float:
    """Steps the warm-up while `step < warmup_iters`, else the main schedule; returns the lr.

    Call once per iteration, before `optimizer.step()`, with the global iteration index (OpenPCDet's
    `accumulated_iter`), also the first iteration after resuming.
    """
    if lr_warmup_scheduler is not None and step < lr_warmup_scheduler.warmup_iters:
        lr_warmup_scheduler.step(step)
    else:
        lr_scheduler.step(step)
    return float(lr_scheduler.optimizer.param_groups[0]["lr"])
