"""pcdet_ev.training.optimization: OpenPCDet's optimizers, lr / momentum schedules, resuming."""

from __future__ import annotations

import io
import math
from typing import Any, Dict, List, Optional, Tuple

import pytest
import torch
import yaml
from easydict import EasyDict
from torch import nn

from pcdet_ev.config import ConfigError
from pcdet_ev.training import (
    OPTIMIZATION_KEYS,
    build_optimizer,
    build_scheduler,
    check_optimization_cfg,
    step_schedulers,
)

# OpenPCDet's kitti_models/pv_rcnn.yaml block, verbatim.
PV_RCNN_OPTIMIZATION = """
BATCH_SIZE_PER_GPU: 2
NUM_EPOCHS: 80
OPTIMIZER: adam_onecycle
LR: 0.01
WEIGHT_DECAY: 0.01
MOMENTUM: 0.9
MOMS: [0.95, 0.85]
PCT_START: 0.4
DIV_FACTOR: 10
DECAY_STEP_LIST: [35, 45]
LR_DECAY: 0.1
LR_CLIP: 0.0000001
LR_WARMUP: False
WARMUP_EPOCH: 1
GRAD_NORM_CLIP: 10
"""


def make_cfg(optimizer: str, **overrides: Any) -> EasyDict:
    cfg = EasyDict(yaml.safe_load(PV_RCNN_OPTIMIZATION))
    cfg.OPTIMIZER = optimizer
    cfg.update(overrides)
    return cfg


def tiny_model(seed: int, batch_norm: bool = False) -> nn.Module:
    # The training loops run without BatchNorm: its CPU kernel takes tens of ms per call when
    # torch's intra-op threads compete for a busy machine, and the schedule does not need it.
    torch.manual_seed(seed)
    norm = nn.BatchNorm1d(6) if batch_norm else nn.Identity()
    return nn.Sequential(nn.Linear(3, 6), norm, nn.ReLU(), nn.Linear(6, 1))


def one_line_error(exc_info: pytest.ExceptionInfo) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg
    return msg


def lr_mom(optimizer: torch.optim.Optimizer) -> Tuple[float, Optional[float]]:
    group = optimizer.param_groups[0]
    if "betas" in group:
        return group["lr"], group["betas"][0]
    return group["lr"], group.get("momentum")


def cos_anneal(start: float, end: float, pct: float) -> float:
    # fastai's annealing_cos, written out for the expected values.
    return end + (start - end) / 2 * (math.cos(math.pi * pct) + 1)


def exact(value: float) -> Any:
    return pytest.approx(value, rel=1e-12, abs=0)


# ------------------------------------------------------------------------------- one-cycle


def test_one_cycle_lr_and_momentum_follow_fastai_cosines() -> None:
    # 10 iterations x 4 epochs = 40 steps; the peak is at int(40 * 0.4) = 16.
    cfg = make_cfg("adam_onecycle", LR=0.01, DIV_FACTOR=10, PCT_START=0.4, MOMS=[0.95, 0.85])
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, warmup = build_scheduler(optimizer, 10, 4, -1, cfg)
    assert warmup is None
    expected = {
        0: (0.001, 0.95),  # LR / DIV_FACTOR, MOMS[0]
        4: (0.01 - 0.0045 * (math.cos(math.pi / 4) + 1), 0.85 + 0.05 * (math.cos(math.pi / 4) + 1)),
        8: (0.0055, 0.90),
        16: (0.01, 0.85),  # the peak
        28: (1e-7 + (0.01 - 1e-7) / 2, 0.90),
        39: (cos_anneal(0.01, 1e-7, 23 / 24), cos_anneal(0.85, 0.95, 23 / 24)),  # last step
        40: (1e-7, 0.95),  # LR / DIV_FACTOR / 1e4, MOMS[0]
        100: (1e-7, 0.95),  # past the end the final values hold
    }
    for step, (lr, mom) in expected.items():
        scheduler.step(step)
        got_lr, got_mom = lr_mom(optimizer)
        assert got_lr == exact(lr), step
        assert got_mom == exact(mom), step
        assert optimizer.param_groups[0]["betas"][1] == 0.99
    assert scheduler.get_last_lr() == [exact(1e-7)]


def test_one_cycle_needs_at_least_one_rising_step() -> None:
    cfg = make_cfg("adam_onecycle", PCT_START=0.4)
    optimizer = build_optimizer(tiny_model(0), cfg)
    with pytest.raises(ConfigError, match=r"^OPTIMIZATION\.PCT_START: 0\.4 of 2 steps"):
        build_scheduler(optimizer, 2, 1, -1, cfg)


def test_cosine_anneal_warms_up_linearly_then_anneals_per_epoch() -> None:
    cfg = make_cfg("adam_cosineanneal", LR=0.01, WARMUP_ITER=10, PCT_START=0.4)
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 4, -1, cfg)
    scheduler.step(0)
    assert lr_mom(optimizer) == (exact(0.01 * 0.33333333), exact(0.95))
    for step in (10, 19):  # epoch 1 of 4, constant within it
        scheduler.step(step)
        assert lr_mom(optimizer)[0] == exact(cos_anneal(0.01, 1e-5, 1 / 4))
    scheduler.step(16)
    assert lr_mom(optimizer)[1] == exact(0.85)


# ------------------------------------------------------------------------- step decay, warm-up


@pytest.mark.parametrize("optimizer_name", ["adam", "sgd"])
def test_step_decay_at_each_decay_epoch(optimizer_name: str) -> None:
    cfg = make_cfg(optimizer_name, LR=0.01, DECAY_STEP_LIST=[2, 3], LR_DECAY=0.1, LR_CLIP=1e-7)
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, warmup = build_scheduler(optimizer, 10, 5, -1, cfg)
    assert warmup is None
    # 10 iterations per epoch: epoch 2 starts at iteration 20, epoch 3 at 30.
    for step, lr in {0: 0.01, 19: 0.01, 20: 0.001, 29: 0.001, 30: 0.0001, 1000: 0.0001}.items():
        assert step_schedulers(scheduler, warmup, step) == exact(lr), step
        assert optimizer.param_groups[0]["lr"] == exact(lr), step


def test_step_decay_is_clipped_below_by_lr_clip_and_accepts_fractional_epochs() -> None:
    cfg = make_cfg("adam", LR=0.01, DECAY_STEP_LIST=[2.5, 3], LR_DECAY=0.1, LR_CLIP=5e-4)
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 5, -1, cfg)
    for step, lr in {24: 0.01, 25: 0.001, 29: 0.001, 30: 5e-4, 49: 5e-4}.items():
        scheduler.step(step)
        assert optimizer.param_groups[0]["lr"] == exact(lr), step


def test_cosine_warmup_then_step_decay() -> None:
    cfg = make_cfg("sgd", LR=0.01, DIV_FACTOR=10, LR_WARMUP=True, WARMUP_EPOCH=1)
    cfg.DECAY_STEP_LIST = [3]
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, warmup = build_scheduler(optimizer, 10, 5, -1, cfg)
    assert warmup is not None
    expected = {
        0: 0.001,  # LR / DIV_FACTOR
        2: 0.001 + 0.009 * (1 - math.cos(0.2 * math.pi)) / 2,
        5: 0.0055,
        9: 0.001 + 0.009 * (1 - math.cos(0.9 * math.pi)) / 2,
        10: 0.01,  # WARMUP_EPOCH * 10 iterations: the step decay takes over
        11: 0.01,  # (the warm-up cosine would be falling again here)
        29: 0.01,
        30: 0.001,
    }
    for step, lr in expected.items():
        assert step_schedulers(scheduler, warmup, step) == exact(lr), step
    assert optimizer.param_groups[0]["momentum"] == 0.9  # the warm-up leaves momentum alone


def test_build_scheduler_writes_the_values_of_the_epoch_after_last_epoch() -> None:
    cfg = make_cfg("adam", LR=0.01, DECAY_STEP_LIST=[2], LR_DECAY=0.1)
    optimizer = build_optimizer(tiny_model(0), cfg)
    build_scheduler(optimizer, 10, 5, -1, cfg)
    assert optimizer.param_groups[0]["lr"] == exact(0.01)
    build_scheduler(optimizer, 10, 5, 1, cfg)  # epochs 0 and 1 done: iteration 20 is next
    assert optimizer.param_groups[0]["lr"] == exact(0.001)


def test_scheduler_state_dict_restores_the_step_values() -> None:
    cfg = make_cfg("adam_onecycle")
    optimizer = build_optimizer(tiny_model(0), cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 4, -1, cfg)
    scheduler.step(16)
    state = scheduler.state_dict()
    peak = lr_mom(optimizer)
    scheduler.step(0)
    assert lr_mom(optimizer) != peak
    scheduler.load_state_dict(state)
    assert lr_mom(optimizer) == peak and scheduler.last_step == 16


def test_step_rejects_a_negative_or_non_integer_index() -> None:
    cfg = make_cfg("adam_onecycle")
    scheduler, _ = build_scheduler(build_optimizer(tiny_model(0), cfg), 10, 4, -1, cfg)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="expected an iteration index >= 0"):
            scheduler.step(bad)


# ------------------------------------------------------------------------------ resuming

ITERS_EACH_EPOCH, EPOCHS = 5, 4
RESUME_CFGS = {
    "adam_onecycle": make_cfg("adam_onecycle", PCT_START=0.4),
    "adam_cosineanneal": make_cfg("adam_cosineanneal", WARMUP_ITER=4),
    "adam_warmup_decay": make_cfg("adam", LR_WARMUP=True, DECAY_STEP_LIST=[2, 3], LR_CLIP=1e-5),
    "sgd_decay": make_cfg("sgd", DECAY_STEP_LIST=[1, 3]),
}


def train(
    model: nn.Module, optimizer: torch.optim.Optimizer, schedulers: Tuple, steps: range
) -> List[Tuple[float, Optional[float]]]:
    """OpenPCDet's iteration order: schedule, forward, backward, clip, step. Returns lr/mom."""
    seen = []
    model.train()
    for it in steps:
        step_schedulers(*schedulers, it)
        seen.append(lr_mom(optimizer))
        gen = torch.Generator().manual_seed(it)  # batch `it` is the same in every run
        x, y = torch.randn(8, 3, generator=gen), torch.randn(8, 1, generator=gen)
        optimizer.zero_grad()
        loss = ((model(x) - y) ** 2).mean()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 10)
        optimizer.step()
    return seen


def resumed_run(cfg: EasyDict, k: int, load_optimizer: bool = True) -> Tuple[List, nn.Module]:
    total = ITERS_EACH_EPOCH * EPOCHS
    model = tiny_model(0)
    optimizer = build_optimizer(model, cfg)
    schedulers = build_scheduler(optimizer, ITERS_EACH_EPOCH, EPOCHS, -1, cfg)
    seen = train(model, optimizer, schedulers, range(k))
    buffer = io.BytesIO()
    ckpt = {"it": k, "model_state": model.state_dict(), "optimizer_state": optimizer.state_dict()}
    torch.save(ckpt, buffer)
    del model, optimizer, schedulers

    buffer.seek(0)
    ckpt = torch.load(buffer, weights_only=True)
    model = tiny_model(123)  # other initial weights: everything must come from the checkpoint
    model.load_state_dict(ckpt["model_state"])
    optimizer = build_optimizer(model, cfg)
    if load_optimizer:
        optimizer.load_state_dict(ckpt["optimizer_state"])
    last_epoch = ckpt["it"] // ITERS_EACH_EPOCH - 1
    schedulers = build_scheduler(optimizer, ITERS_EACH_EPOCH, EPOCHS, last_epoch, cfg)
    seen += train(model, optimizer, schedulers, range(ckpt["it"], total))
    return seen, model


@pytest.mark.parametrize("k", [3, 12])  # inside the warm-up / one-cycle rise, and mid-epoch later
@pytest.mark.parametrize("name", sorted(RESUME_CFGS))
def test_resume_at_iteration_k_equals_an_uninterrupted_run(name: str, k: int) -> None:
    cfg = RESUME_CFGS[name]
    model = tiny_model(0)
    optimizer = build_optimizer(model, cfg)
    schedulers = build_scheduler(optimizer, ITERS_EACH_EPOCH, EPOCHS, -1, cfg)
    straight = train(model, optimizer, schedulers, range(ITERS_EACH_EPOCH * EPOCHS))
    assert len({lr for lr, _ in straight[k:]}) > 1  # the schedule moves after k

    resumed, resumed_model = resumed_run(cfg, k)
    assert resumed == straight  # exact lr and momentum at every iteration
    straight_state, resumed_state = model.state_dict(), resumed_model.state_dict()
    for key, value in straight_state.items():  # bit for bit
        assert torch.equal(value, resumed_state[key]), key

    # The check is sensitive: dropping the optimizer state (Adam moments, SGD momentum buffers)
    # changes the weights, though the schedule is the same.
    _, amnesic = resumed_run(cfg, k, load_optimizer=False)
    assert not all(torch.equal(p, q) for p, q in zip(model.parameters(), amnesic.parameters()))


# ------------------------------------------------------------------------------- optimizers


def test_adam_and_sgd_get_their_hyper_parameters() -> None:
    model = tiny_model(0)
    adam = build_optimizer(model, make_cfg("adam", LR=0.003, WEIGHT_DECAY=0.001))
    assert type(adam) is torch.optim.Adam
    group = adam.param_groups[0]
    assert (group["lr"], group["weight_decay"], group["decoupled_weight_decay"]) == (
        0.003,
        0.001,
        False,
    )
    sgd = build_optimizer(model, make_cfg("sgd", LR=0.02, WEIGHT_DECAY=0.0001, MOMENTUM=0.8))
    assert type(sgd) is torch.optim.SGD
    group = sgd.param_groups[0]
    assert (group["lr"], group["weight_decay"], group["momentum"]) == (0.02, 0.0001, 0.8)
    for optimizer in (adam, sgd):
        assert len(optimizer.param_groups) == 1
        assert optimizer.param_groups[0]["params"] == list(model.parameters())


def test_adam_onecycle_is_adamw_with_betas_and_decay_on_every_parameter() -> None:
    model = tiny_model(0, batch_norm=True)
    optimizer = build_optimizer(model, make_cfg("adam_onecycle", WEIGHT_DECAY=0.01))
    assert type(optimizer) is torch.optim.AdamW
    group = optimizer.param_groups[0]
    assert (group["betas"], group["weight_decay"]) == ((0.9, 0.99), 0.01)
    assert group["params"] == list(model.parameters())  # BatchNorm weight and bias included

    beta2 = build_optimizer(model, make_cfg("adam_onecycle", BETAS=[0.9, 0.999]))
    scheduler, _ = build_scheduler(beta2, 10, 4, -1, make_cfg("adam_onecycle"))
    scheduler.step(16)
    assert beta2.param_groups[0]["betas"] == (exact(0.85), 0.999)  # beta1 from MOMS


def test_adam_onecycle_decay_is_decoupled_and_reaches_batchnorm() -> None:
    # With zero gradients the Adam update is exactly 0, so only the decay p *= 1 - lr * wd
    # (fastai's true_wd, bn_wd) moves a parameter. Coupled L2 (Adam's weight_decay) would move
    # each one by about lr instead.
    model = tiny_model(0, batch_norm=True)
    cfg = make_cfg("adam_onecycle", LR=0.01, WEIGHT_DECAY=0.05)
    optimizer = build_optimizer(model, cfg)
    scheduler, _ = build_scheduler(optimizer, 10, 4, -1, cfg)
    scheduler.step(16)  # lr 0.01
    before = [p.detach().clone() for p in model.parameters()]
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    assert isinstance(model[1], nn.BatchNorm1d)
    for old, new in zip(before, model.parameters()):
        assert torch.equal(new.detach(), old * (1 - 0.01 * 0.05))


def test_frozen_parameters_are_not_updated() -> None:
    model = tiny_model(0)
    model[0].weight.requires_grad_(False)
    frozen = model[0].weight.detach().clone()
    cfg = make_cfg("adam_onecycle")
    optimizer = build_optimizer(model, cfg)
    build_scheduler(optimizer, 10, 4, -1, cfg)
    model(torch.randn(4, 3)).sum().backward()
    optimizer.step()
    assert torch.equal(model[0].weight, frozen)
    assert not torch.equal(model[3].weight, tiny_model(0)[3].weight)


# ----------------------------------------------------------------------------- config checks


def test_openpcdet_config_block_passes_and_every_openpcdet_key_is_documented() -> None:
    check_optimization_cfg(make_cfg("adam_onecycle"), where="pv_rcnn.yaml")
    # Every key under OPTIMIZATION in OpenPCDet's tools/cfgs, plus LOSS_SCALE_FP16 / USE_AMP
    # that its train tools read with .get().
    openpcdet_keys = (
        "BATCH_SIZE_PER_GPU NUM_EPOCHS OPTIMIZER LR WEIGHT_DECAY MOMENTUM MOMS PCT_START "
        "DIV_FACTOR DECAY_STEP_LIST LR_DECAY LR_CLIP LR_WARMUP WARMUP_EPOCH GRAD_NORM_CLIP "
        "LOSS_SCALE_FP16 BETAS WARMUP_ITER USE_AMP"
    ).split()
    assert sorted(OPTIMIZATION_KEYS) == sorted(openpcdet_keys)
    assert all(OPTIMIZATION_KEYS[key].doc.strip() for key in openpcdet_keys)


def test_unknown_key_is_one_line_naming_the_key_and_the_allowed_ones() -> None:
    cfg = make_cfg("adam", LR_DECAYY=0.1)
    with pytest.raises(ConfigError) as exc_info:
        check_optimization_cfg(cfg, where="cfgs/model.yaml")
    msg = one_line_error(exc_info)
    assert msg.startswith("cfgs/model.yaml: OPTIMIZATION: unknown key 'LR_DECAYY' (allowed: ")
    assert "LR_DECAY, " in msg and "GRAD_NORM_CLIP" in msg
    with pytest.raises(ConfigError, match=r"^OPTIMIZATION: unknown key 'LR_DECAYY'"):
        build_optimizer(tiny_model(0), cfg)


def test_unknown_optimizer_names_the_known_ones() -> None:
    with pytest.raises(ConfigError) as exc_info:
        build_optimizer(tiny_model(0), make_cfg("adamw"))
    assert one_line_error(exc_info) == (
        "OPTIMIZATION.OPTIMIZER: unknown optimizer 'adamw' "
        "(known: adam, adam_cosineanneal, adam_onecycle, sgd)"
    )


BAD_VALUES: Dict[str, List[Any]] = {
    "LR": [-0.01, 0, True, "0.01", None],
    "PCT_START": [0, 1, 1.5, -0.1],
    "MOMS": [[0.95], [0.95, 0.85, 0.8], "ab", [0.95, "x"], 0.9, [0.95, 1.0]],
    "WEIGHT_DECAY": [-0.01],
    "DIV_FACTOR": [0, -10],
    "DECAY_STEP_LIST": [35, [35, -1], "35"],
    "LR_DECAY": [0],
    "LR_CLIP": [-1e-7],
    "LR_WARMUP": ["False", 0],
    "GRAD_NORM_CLIP": [0],
    "BATCH_SIZE_PER_GPU": [0, 2.5],
    "NUM_EPOCHS": [0],
}


@pytest.mark.parametrize(
    "key,value", [(key, value) for key, values in BAD_VALUES.items() for value in values]
)
def test_bad_value_is_one_line_naming_the_key(key: str, value: Any) -> None:
    with pytest.raises(ConfigError) as exc_info:
        check_optimization_cfg(make_cfg("adam_onecycle", **{key: value}), where="m.yaml")
    assert one_line_error(exc_info).startswith(f"m.yaml: OPTIMIZATION.{key}: expected ")


def test_a_yaml_string_number_gets_a_hint() -> None:
    cfg = make_cfg("adam", LR_CLIP=yaml.safe_load("x: 1e-7")["x"])
    with pytest.raises(ConfigError, match=r"OPTIMIZATION\.LR_CLIP: .*got '1e-7'; YAML reads"):
        check_optimization_cfg(cfg)


@pytest.mark.parametrize(
    "optimizer_name,drop,message",
    [
        ("sgd", "MOMENTUM", "missing key 'MOMENTUM' (OPTIMIZER sgd reads it)"),
        ("adam_onecycle", "MOMS", "missing key 'MOMS' (OPTIMIZER adam_onecycle reads it)"),
        ("adam", "LR_DECAY", "missing key 'LR_DECAY' (OPTIMIZER adam reads it)"),
        ("adam", "OPTIMIZER", "missing key 'OPTIMIZER'"),
    ],
)
def test_missing_key_names_it(optimizer_name: str, drop: str, message: str) -> None:
    cfg = make_cfg(optimizer_name)
    del cfg[drop]
    with pytest.raises(ConfigError) as exc_info:
        check_optimization_cfg(cfg)
    assert message in one_line_error(exc_info)


@pytest.mark.parametrize(
    "optimizer_name,overrides,message",
    [
        ("adam_onecycle", {"LR_WARMUP": True}, "OPTIMIZATION.LR_WARMUP: true has no effect"),
        ("adam", {"BETAS": [0.9, 0.999]}, "OPTIMIZATION.BETAS: not read by OPTIMIZER adam"),
        ("sgd", {"LR_WARMUP": True, "WARMUP_EPOCH": 0}, "OPTIMIZATION.WARMUP_EPOCH: expected > 0"),
        ("adam_onecycle", {"WARMUP_ITER": 5}, "OPTIMIZATION.WARMUP_ITER: not read by"),
    ],
)
def test_a_key_that_would_be_silently_ignored_is_an_error(
    optimizer_name: str, overrides: Dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError) as exc_info:
        check_optimization_cfg(make_cfg(optimizer_name, **overrides))
    assert one_line_error(exc_info).startswith(message)


def test_build_scheduler_rejects_bad_iteration_counts() -> None:
    cfg = make_cfg("adam_onecycle")
    optimizer = build_optimizer(tiny_model(0), cfg)
    with pytest.raises(ValueError, match="total_iters_each_epoch must be an integer >= 1, got 0"):
        build_scheduler(optimizer, 0, 4, -1, cfg)
    with pytest.raises(ValueError, match="last_epoch must be an integer >= -1, got -2"):
        build_scheduler(optimizer, 10, 4, -2, cfg)
