"""The head contract: what every model module gives the trainer, the evaluator and the Hub code.

A head is a config dataclass (`HeadConfig`: hyperparameters, one docstring per field, and `data_needs()`)
and an `nn.Module` subclass of `HeadModel` built from (config, DataSpec) whose `forward(batch: Batch)`
returns a `HeadOutput`. The trainer asks the config what the data pipeline must compute, builds the
model, calls `prepare()` once on the training data, then calls `forward(batch)` every step. Nothing
else about a head is probed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

from seqrl.data.spec import DataNeeds, DataSpec
from seqrl.data.windows import FlatEpisodes


class HeadConfig(Protocol):
    """A head's hyperparameters (a frozen dataclass)."""

    def data_needs(self) -> DataNeeds:
        """What the data pipeline must compute for this head: window length, values, hindsight goals."""


@dataclass
class HeadOutput:
    """What every head's forward(batch) returns to the trainer."""

    loss: torch.Tensor  # [] scalar to minimize
    metrics: dict[str, torch.Tensor]  # [] detached scalars, averaged over each log window and logged


class HeadModel(nn.Module):
    """Base of every head: keeps its config and DataSpec; `prepare` fits data-dependent state."""

    def __init__(self, cfg: HeadConfig, spec: DataSpec):
        super().__init__()
        self.cfg, self.spec = cfg, spec

    def prepare(self, flat: FlatEpisodes) -> None:
        """Fit whatever the head learns from the whole training set before the first step (default: nothing)."""
