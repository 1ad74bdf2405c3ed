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

    obs_shape: list[int]
    """Shape of one stored observation: [obs_dim] for a vector, [H, W], [C, H, W] or [H, W, C] for a uint8
    image (with frame_stack > 1: one frame; the model sees the last frame_stack frames)."""
    act_dim: int
    """Length of the action vector (1 for discrete actions)."""
    discrete: bool
    """True when actions are integers in [0, num_actions)."""
    frame_stack: int = 1
    """Frames per model input: the env stacks this many (gymnasium's FrameStackObservation), the data stores
    each frame once and the sampler stacks them by index."""
    num_actions: int = 0
    """Number of discrete actions (0 for continuous)."""
    action_low: list[float] = field(default_factory=list)
    """Lower bound per action dimension (continuous)."""
    action_high: list[float] = field(default_factory=list)
    """Upper bound per action dimension (continuous)."""
    state_mean: list[float] = field(default_factory=list)
    """Per-dimension mean of vector observations over all transitions (empty for images: pixels / 255)."""
    state_std: list[float] = field(default_factory=list)
    """Per-dimension standard deviation of vector observations (floored at 1e-6; empty for images)."""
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
        obs_shape = list(data.episodes[0]["observations"].shape[1:])
        if len(obs_shape) == 1:
            obs = np.concatenate([e["observations"] for e in data.episodes]).astype(np.float64)
            state_mean, state_std = obs.mean(0).tolist(), np.maximum(obs.std(0), MIN_STD).tolist()
        else:  # images: uint8 frames the encoder scales to [0, 1]
            state_mean, state_std = [], []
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
                   obs_shape=obs_shape, frame_stack=int(md.get("frame_stack", 1)), act_dim=act_dim,
                   discrete=data.discrete, num_actions=n, action_low=low, action_high=high, state_mean=state_mean,
                   state_std=state_std,
                   max_ep_len=max(max_ep_len or md.get("max_episode_steps") or 0, longest), longest_episode=longest,
                   reward_scale=max(float(np.mean(np.abs(rewards))), MIN_STD),
                   env_id=md.get("env_id"), env_kwargs=md.get("env_kwargs", {}), dataset=source,
                   return_min=float(returns.min()), return_mean=float(returns.mean()),
                   return_max=float(returns.max()), ref_min_return=md.get("ref_min_return"),
                   ref_max_return=md.get("ref_max_return"))

    @property
    def is_image(self) -> bool:
        """True for image observations (a stored observation has 2 or 3 dimensions)."""
        return len(self.obs_shape) > 1

    @property
    def obs_dim(self) -> int:
        """Values in one stored observation (the vector's length)."""
        return int(np.prod(self.obs_shape))

    @property
    def input_shape(self) -> tuple[int, ...]:
        """Shape of one observation as a policy and the model see it: [frame_stack, *frame] when frames are
        stacked, else obs_shape."""
        return (self.frame_stack, *self.obs_shape) if self.frame_stack > 1 else tuple(self.obs_shape)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DataSpec":
        names = {f.name for f in dataclasses.fields(cls)}
        if "obs_shape" not in d and "obs_dim" in d:  # written before image observations: a vector
            d = {**d, "obs_shape": [int(d["obs_dim"])]}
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
