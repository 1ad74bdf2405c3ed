"""What a model must know about its data to run: spaces, normalization, env, return statistics.

Computed from the dataset at training time and saved in the model's config.json, so a saved model
runs with nothing else. Never edited after it is made.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np


@dataclass(frozen=True)
class DataSpec:
    """Dimensions, action space, normalization statistics and provenance of a training set."""

    obs_dim: int
    """Length of the (flattened) observation vector."""
    act_dim: int
    """Length of the action vector (1 for discrete actions)."""
    discrete: bool
    """True when actions are integers in [0, num_actions)."""
    num_actions: int = 0
    """Number of discrete actions (0 for continuous)."""
    action_low: list[float] = field(default_factory=list)
    """Lower bound per action dimension (continuous)."""
    action_high: list[float] = field(default_factory=list)
    """Upper bound per action dimension (continuous)."""
    state_mean: list[float] = field(default_factory=list)
    """Per-dimension mean of observations over all transitions."""
    state_std: list[float] = field(default_factory=list)
    """Per-dimension standard deviation of observations (floored at 1e-6)."""
    max_ep_len: int = 1000
    """Longest episode the timestep embedding covers (env time limit, or the longest in the data)."""
    goal_dim: int = 0
    """Length of the env's goal vector (goal-conditioned data with achieved_goal/desired_goal; 0 otherwise)."""
    goal_mean: list[float] = field(default_factory=list)
    """Per-dimension mean of achieved goals."""
    goal_std: list[float] = field(default_factory=list)
    """Per-dimension standard deviation of achieved goals (floored at 1e-6)."""
    longest_episode: int = 1000
    """Steps of the longest episode in the data (RvS-R's horizon H)."""
    reward_scale: float = 1.0
    """Mean absolute reward per step in the data (RvS-R divides its average return-to-go by it)."""
    env_id: Optional[str] = None
    """Gymnasium env id the data came from."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for gymnasium.make."""
    dataset: str = ""
    """Where the data came from (path or id)."""
    return_min: float = 0.0
    """Lowest episode return in the data."""
    return_mean: float = 0.0
    """Mean episode return in the data."""
    return_max: float = 0.0
    """Highest episode return in the data."""
    ref_min_return: Optional[float] = None
    """Return of a random policy, for normalized scores."""
    ref_max_return: Optional[float] = None
    """Return of an expert policy, for normalized scores."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DataSpec":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.state_mean, np.float32), np.asarray(self.state_std, np.float32)
