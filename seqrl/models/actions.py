"""Continuous actions in [-1, 1] units: what every head predicts (tanh) and regresses on."""

from __future__ import annotations

import torch
from torch import nn

from seqrl.data.spec import DataSpec


class UnitActions(nn.Module):
    """Maps raw actions in the env's Box bounds to [-1, 1] and back (identity for unbounded spaces)."""

    def __init__(self, spec: DataSpec):
        super().__init__()
        low = torch.tensor(spec.action_low, dtype=torch.float32)
        high = torch.tensor(spec.action_high, dtype=torch.float32)
        self.bounded = bool(len(low) and torch.isfinite(low).all() and torch.isfinite(high).all())
        self.register_buffer("low", low, persistent=False)
        self.register_buffer("high", high, persistent=False)

    def to_unit(self, actions: torch.Tensor) -> torch.Tensor:
        """[..., act_dim] raw -> [..., act_dim] in [-1, 1]."""
        if not self.bounded:
            return actions
        return (2 * (actions - self.low) / (self.high - self.low) - 1).clamp(-1, 1)

    def from_unit(self, unit: torch.Tensor) -> torch.Tensor:
        """[..., act_dim] in [-1, 1] -> raw actions within the bounds."""
        if not self.bounded:
            return unit
        return self.low + (unit + 1) * 0.5 * (self.high - self.low)
