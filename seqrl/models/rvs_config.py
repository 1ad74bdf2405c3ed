"""RvS / BC hyperparameters and the options `seqrl eval` passes to their policy; importable without torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from seqrl.config import ENCODERS, check_choice
from seqrl.data.spec import DataNeeds
from seqrl.errors import SeqrlError

CONDITIONINGS = ("reward", "goal", "none")


@dataclass(frozen=True)
class RvSConfig:
    """RvS / BC hyperparameters (defaults: the RvS paper's MLP)."""

    hidden_dim: int = 1024
    """Width of each hidden layer."""
    n_layers: int = 2
    """Number of hidden ReLU layers."""
    dropout: float = 0.0
    """Dropout after each hidden layer."""
    conditioning: str = "reward"
    """What the policy is conditioned on: reward (RvS-R), goal (RvS-G) or none (BC). Set by --algo."""
    goal_dims: list[int] = field(default_factory=list)
    """Observation dimensions that form the goal for RvS-G (empty: the whole observation)."""
    encoder: str = "auto"
    """Observation input: linear (the normalized vector itself), nature_cnn (uint8 images encoded to hidden_dim
    features), or auto: chosen by the data."""

    def __post_init__(self) -> None:
        if self.hidden_dim < 1 or self.n_layers < 0:
            raise SeqrlError("--hidden-dim must be >= 1 and --n-layers >= 0")
        if not 0 <= self.dropout < 1:
            raise SeqrlError(f"--dropout must be in [0, 1); got {self.dropout}")
        check_choice(self.encoder, ENCODERS, "--encoder")
        if self.conditioning not in CONDITIONINGS:
            raise SeqrlError(f"conditioning must be one of {', '.join(CONDITIONINGS)}; got {self.conditioning!r}")

    def data_needs(self) -> DataNeeds:
        """RvS sees one step (windows of length 1); RvS-G also a hindsight goal per window."""
        return DataNeeds(context_len=1, hindsight_goals=self.conditioning == "goal")


@dataclass(frozen=True)
class RewardOptions:
    """Evaluation options of an RvS-R policy."""

    hold_target: bool = False
    """RvS-R: keep w = target / H constant (the paper's form) instead of decrementing it by rewards."""


@dataclass(frozen=True)
class GoalOptions:
    """Evaluation options of an RvS-G policy."""

    goal: Optional[list[float]] = None
    """RvS-G: the goal, one value per goal dimension (repeat --goal V for each; default: the env's goal)."""
