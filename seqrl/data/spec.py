"""What a model must know about its data to run: spaces, normalization, env, return statistics.

Computed from the dataset at training time and saved in the model's config.json, so a saved model
runs with nothing else. Never edited after it is made.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from seqrl.data.episodes import Episodes

MIN_STD = 1e-6  # floor of every standard deviation, so constant dimensions normalize to 0, not NaN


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

    @classmethod
    def from_episodes(cls, data: Episodes, source: str, max_ep_len: Optional[int] = None) -> "DataSpec":
        """The spec of a validated dataset: dimensions, action bounds, state and return statistics."""
        md = data.metadata
        obs = np.concatenate([e["observations"] for e in data.episodes]).astype(np.float64)
        act = np.concatenate([e["actions"] for e in data.episodes])
        returns = data.returns
        space = md.get("action_space") or {}
        if data.discrete:
            n = int(space.get("n", int(act.max()) + 1))
            low, high, act_dim = [], [], 1
        else:
            n, act_dim = 0, act.shape[1]
            if space.get("type") == "Box":
                low, high = list(space["low"]), list(space["high"])
            else:  # no env known: the data's own range, widened by 1 where a dimension is constant
                lo, hi = act.min(0), act.max(0)
                flat_dim = hi <= lo
                low, high = np.where(flat_dim, lo - 1, lo).tolist(), np.where(flat_dim, hi + 1, hi).tolist()
        longest = int(data.lengths.max())
        goal_fields = {}
        if data.has_goals:
            goals = np.concatenate([e["achieved_goal"] for e in data.episodes]).astype(np.float64)
            goal_fields = {"goal_dim": goals.shape[1], "goal_mean": goals.mean(0).tolist(),
                           "goal_std": np.maximum(goals.std(0), MIN_STD).tolist()}
        rewards = np.concatenate([e["rewards"] for e in data.episodes])
        return cls(**goal_fields,
                   obs_dim=obs.shape[1], act_dim=act_dim, discrete=data.discrete, num_actions=n, action_low=low,
                   action_high=high, state_mean=obs.mean(0).tolist(),
                   state_std=np.maximum(obs.std(0), MIN_STD).tolist(),
                   max_ep_len=max(max_ep_len or md.get("max_episode_steps") or 0, longest), longest_episode=longest,
                   reward_scale=max(float(np.mean(np.abs(rewards))), MIN_STD),
                   env_id=md.get("env_id"), env_kwargs=md.get("env_kwargs", {}), dataset=source,
                   return_min=float(returns.min()), return_mean=float(returns.mean()),
                   return_max=float(returns.max()), ref_min_return=md.get("ref_min_return"),
                   ref_max_return=md.get("ref_max_return"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DataSpec":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.state_mean, np.float32), np.asarray(self.state_std, np.float32)


@dataclass(frozen=True)
class DataNeeds:
    """What the data pipeline computes for a head (each head config's `data_needs()`)."""

    context_len: int
    """K: steps per training window."""
    discount: Optional[float] = None
    """Discount of the per-step value (TT's value token); None: no values are computed."""
    termination_penalty: float = 0.0
    """Added to a terminating step's reward before values are computed."""
    hindsight_goals: bool = False
    """Draw one hindsight goal per window from the same episode's future (RvS-G)."""
