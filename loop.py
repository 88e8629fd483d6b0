"""The training loop's skeleton, shared by the VLA loop (train.py) and the toy curriculum's stages 0 and 1.

One step of each: the lr its schedule gives, a forward pass on a fresh batch, the backward pass, one AdamW
update; what a loop does besides (logging, saving, its progress figures) runs once the weights have moved.

What it leaves out: gradient accumulation and clipping (OpenVLA's vla-scripts/finetune.py clips nothing).
"""
from __future__ import annotations

from typing import Callable

import torch


def adamw(params: list, cfg) -> torch.optim.AdamW:
    """AdamW at cfg.lr with cfg.weight_decay (OpenVLA vla-scripts/finetune.py; each loop sets its step's lr,
    `lr_at`) in torch's fused kernel: the same update rule (equal up to float rounding) in one pass over all
    tensors rather than several small ops per tensor, which add up over a small model's many small tensors
    (docs/tiny_run.md)."""
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)


def lr_at(cfg, step: int, steps: int | None = None) -> float:
    """The lr at `step` of a loop of `steps` (cfg.max_steps, the VLA loop's, by default; stages 0 and 1 pass
    their own): constant (OpenVLA), or with cfg.cooldown = c constant until the last c of the steps, then
    linearly down to 0 (the cooldown of a warmup-stable-decay schedule)."""
    steps = cfg.max_steps if steps is None else steps
    start = steps * (1.0 - cfg.cooldown)
    if step < start:
        return cfg.lr
    return cfg.lr * (steps - step) / (steps - start)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> float:
    """Every parameter group steps at `lr`; returns it (the VLA loop logs it)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    return lr


def run(optimizer: torch.optim.Optimizer, steps: int, lr_of: Callable[[int], float], step: Callable, *,
        after: Callable | None = None, start: int = 0, desc: str | None = None, show: bool = True) -> None:
    """Steps `start` .. `steps` - 1 under a progress bar. `step(i)` -> (loss, out): the forward pass of step i on
    a fresh batch (it may raise first, e.g. on a non-finite loss, leaving the weights as they were);
    `after(i, out, lr, bar)` runs once the update is done."""
    from tqdm import tqdm

    bar = tqdm(range(start, steps), initial=start, total=steps, desc=desc, disable=not show, dynamic_ncols=True)
    for i in bar:
        lr = set_lr(optimizer, lr_of(i))
        loss, out = step(i)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if after is not None:
            after(i, out, lr, bar)
    bar.close()
