"""The Policy interface every head's policy (and every behaviour policy for `seqrl collect`) implements.

Policies are batched over env slots: the rollout passes the indices of the slots it steps.
"""

from __future__ import annotations

from typing import Optional, Protocol

import numpy as np
import torch


class Policy(Protocol):
    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        """Begin new episodes in env `slots` ([M] int) commanded to reach `targets` ([M] raw return);
        `episodes` ([M]) are their indices, for policies with per-episode randomness."""

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        """obs [M, obs_dim] (or uint8 images [M, *input_shape]) and the reward of each slot's previous step
        ([M]; ignored at an episode's first step) -> actions [M, act_dim] (or [M] ints). Goal envs also pass
        their desired goals [M, goal_dim]."""


def observation_tensor(obs: np.ndarray) -> torch.Tensor:
    """Env observations [M, *input_shape] as a model takes them: uint8 images as they are, vectors as float32."""
    return torch.as_tensor(obs, dtype=torch.uint8 if obs.dtype == np.uint8 else torch.float32)


class EpisodeSeeded:
    """Per-slot generators reseeded from (seed, episode index) at each reset, so a policy's randomness does
    not depend on --num-envs or on the order in which slots finish."""

    def __init__(self, seed: int):
        self.seed = seed
        self.rngs: dict[int, np.random.Generator] = {}

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        for j, slot in enumerate(slots):
            ep = int(episodes[j]) if episodes is not None else int(slot)
            self.rngs[int(slot)] = np.random.default_rng([self.seed, ep])
