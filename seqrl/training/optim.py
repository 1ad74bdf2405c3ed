"""The optimizer's parameter groups and the learning-rate schedule."""

from __future__ import annotations

import contextlib
import math
from typing import Any, Iterator, Optional

import torch

from seqrl.config import TrainConfig

COSINE_FLOOR = 0.1  # the cosine schedule decays to this fraction of --lr at --steps


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of --lr after `step` optimizer steps: linear warmup, then constant, cosine to COSINE_FLOOR,
    or linear to 0 at --steps."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return 1.0
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    if cfg.schedule == "linear":
        return 1.0 - progress
    return COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * progress))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Decay matrices and embeddings (ndim >= 2); leave biases and LayerNorm weights alone."""
    params = [p for p in model.parameters() if p.requires_grad]
    return [{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
            {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]


class EMA:
    """Exponential moving average of a model's parameters: avg <- decay * avg + (1 - decay) * param."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().clone() for n, p in model.named_parameters()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for name, p in model.named_parameters():
            self.shadow[name].lerp_(p.detach(), 1.0 - self.decay)

    @contextlib.contextmanager
    def applied(self, model: torch.nn.Module) -> Iterator[torch.nn.Module]:
        """The model with the averaged weights in place of its own, restored on exit."""
        raw = {n: p.detach().clone() for n, p in model.named_parameters()}
        with torch.no_grad():
            for name, p in model.named_parameters():
                p.copy_(self.shadow[name])
        try:
            yield model
        finally:
            with torch.no_grad():
                for name, p in model.named_parameters():
                    p.copy_(raw[name])


def evaluated_weights(model: torch.nn.Module, ema: Optional[EMA]) -> contextlib.AbstractContextManager:
    """The model as it is evaluated and saved: with the EMA's weights in place while inside, if there is one."""
    return ema.applied(model) if ema is not None else contextlib.nullcontext(model)
