"""Behaviour policies for `seqrl collect`: uniform random and scripted experts, optionally noisy (Gaussian on
continuous actions, epsilon-random on discrete ones).

All implement the Policy interface, so collection is a recorded rollout.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional

import numpy as np

from seqrl.errors import SeqrlError
from seqrl.policies.base import EpisodeSeeded
from seqrl.policies.experts import EXPERTS


class RandomPolicy(EpisodeSeeded):
    """Uniform samples from a Box or Discrete action space."""

    def __init__(self, action_space: Any, seed: int):
        super().__init__(seed)
        self.space = action_space

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        if hasattr(self.space, "n"):
            return np.array([self.rngs[int(s)].integers(self.space.n) for s in slots])
        return np.stack([self.rngs[int(s)].uniform(self.space.low, self.space.high).astype(self.space.dtype)
                         for s in slots])


class ScriptedPolicy(EpisodeSeeded):
    """A scripted controller with optional noise of level `noise`: continuous actions get Gaussian noise of
    that std, clipped to the bounds; discrete ones are replaced by a uniform random action with that
    probability (epsilon-greedy around the expert)."""

    def __init__(self, controller: Callable[..., np.ndarray], action_space: Any, noise: float, seed: int,
                 gain: float = 1.0):
        super().__init__(seed)
        self.controller, self.noise, self.gain = controller, noise, gain
        self.space = action_space

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        a = self.controller(obs, goal=goal, gain=self.gain, slots=slots)
        if hasattr(self.space, "n"):
            if self.noise > 0:
                rngs = [self.rngs[int(s)] for s in slots]
                explore = np.array([r.random() < self.noise for r in rngs])
                random = np.array([r.integers(self.space.n) for r in rngs])
                a = np.where(explore, random, a)
            return np.asarray(a, np.int64)
        if self.noise > 0:
            a = a + np.stack([self.rngs[int(s)].normal(0.0, self.noise, size=a.shape[1:]) for s in slots])
        return np.clip(a, self.space.low, self.space.high).astype(np.float32)


def make_behaviour_policy(spec: str, env_id: str, envs: list[Any], seed: int,
                          expert_gain: float = 1.0) -> Any:
    """Parse --policy random|expert|expert:NOISE_STD into a behaviour policy over the rollout's env slots `envs`
    (model:DIR is seqrl.evaluation.collect's)."""
    kind, _, arg = spec.partition(":")
    space = envs[0].action_space
    if kind == "random" and not arg:
        return RandomPolicy(space, seed)
    if kind == "expert":
        if env_id not in EXPERTS:
            raise SeqrlError(f"no scripted expert for {env_id}; experts exist for {', '.join(EXPERTS)}")
        try:
            noise = float(arg) if arg else 0.0
        except ValueError:
            raise SeqrlError(f"--policy expert:NOISE_STD needs a number, got {arg!r}") from None
        if not math.isfinite(noise) or noise < 0 or (hasattr(space, "n") and noise > 1):
            raise SeqrlError(f"--policy expert:NOISE_STD must be >= 0 (and <= 1, a probability, for discrete "
                             f"actions); got {noise}")
        if expert_gain <= 0:
            raise SeqrlError(f"--expert-gain must be > 0, got {expert_gain}")
        return ScriptedPolicy(EXPERTS[env_id](envs), space, noise, seed, expert_gain)
    raise SeqrlError(f"unknown --policy {spec!r}; use random, expert, expert:NOISE_STD or model:DIR")
