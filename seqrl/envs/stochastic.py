"""Make any gymnasium env stochastic in a controlled way (for the return-conditioning diagnostics).

Discrete actions: with probability `p` a uniformly random action replaces the chosen one.
Continuous actions: Gaussian noise of std `noise_std` (clipped to the bounds), and on MuJoCo envs,
with probability `push_prob` per step, a random external force of size `push_force` on a random body
for that step. All randomness comes from the wrapper's own np_random, seeded by reset(seed=...).
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

from seqrl.errors import SeqrlError


class StochasticActions(gym.Wrapper):
    def __init__(self, env: gym.Env, p: float = 0.0, noise_std: float = 0.0, push_prob: float = 0.0,
                 push_force: float = 0.0):
        super().__init__(env)
        for name, v in (("p", p), ("push_prob", push_prob)):
            if not 0 <= v <= 1:
                raise SeqrlError(f"{name} must be in [0, 1]; got {v}")
        if noise_std < 0 or push_force < 0:
            raise SeqrlError("noise_std and push_force must be >= 0")
        self.p, self.noise_std, self.push_prob, self.push_force = p, noise_std, push_prob, push_force
        self._rng = np.random.default_rng()

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5EED])
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any):
        space = self.env.action_space
        if isinstance(space, gym.spaces.Discrete):
            if self._rng.random() < self.p:
                action = int(self._rng.integers(space.n))
        elif isinstance(space, gym.spaces.Box) and self.noise_std > 0:
            action = np.clip(np.asarray(action) + self._rng.normal(0, self.noise_std, space.shape), space.low,
                             space.high).astype(space.dtype)
        data = getattr(self.env.unwrapped, "data", None)
        if data is not None and hasattr(data, "xfrc_applied") and self.push_prob > 0:
            data.xfrc_applied[:] = 0.0
            if self._rng.random() < self.push_prob:
                body = int(self._rng.integers(1, data.xfrc_applied.shape[0]))
                direction = self._rng.normal(size=3)
                data.xfrc_applied[body, :3] = self.push_force * direction / np.linalg.norm(direction)
        return self.env.step(action)


def make_stochastic(env_id: str, **kwargs: Any) -> gym.Env:
    """Entry point for `seqrl/Stochastic-v0`: --env-kwargs '{"env_id": "Hopper-v5", "noise_std": 0.1}'."""
    inner = {k: kwargs.pop(k) for k in list(kwargs) if k not in ("p", "noise_std", "push_prob", "push_force")}
    return StochasticActions(gym.make(env_id, **inner), **kwargs)
