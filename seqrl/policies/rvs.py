"""RvS and BC rollout policy, with the options `seqrl eval` may pass to it."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from seqrl.data.targets import average_reward_to_go, decrement_target
from seqrl.errors import SeqrlError
from seqrl.models.rvs import RvSModel
from seqrl.policies.base import observation_tensor


class RvSPolicy:
    """Rollout state of an RvS/BC policy over env slots.

    RvS-R: the remaining target drops by each reward received and w = remaining / (H - t); with
    hold_target the paper's constant form w = target / H is used instead. RvS-G: a fixed goal, or the
    env's desired goal. BC: the observation only.
    """

    def __init__(self, model: RvSModel, num_envs: int, hold_target: bool = False, goal: Optional[list[float]] = None):
        self.model = model.eval()
        self.hold_target = hold_target
        self.remaining = np.zeros(num_envs)  # [num_envs] float64 return still to get
        self.initial = np.zeros(num_envs)  # [num_envs] float64 commanded return
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.goal = None
        if model.cfg.conditioning == "goal":
            if goal is not None and len(goal) not in (len(model.goal_index), model.spec.goal_dim or model.spec.obs_dim):
                raise SeqrlError(f"--goal has {len(goal)} values; this model's goals have {len(model.goal_index)}")
            self.goal = None if goal is None else torch.tensor(goal, dtype=torch.float32)

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        self.remaining[slots] = targets
        self.initial[slots] = targets
        self.t[slots] = 0

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        """obs [M, *input_shape], last_reward [M], goal [M, goal_dim] or None -> actions [M, act_dim] or [M]."""
        first = self.t[slots] == 0
        self.remaining[slots] = np.where(first, self.remaining[slots],
                                         decrement_target(self.remaining[slots], last_reward))
        horizon = self.model.spec.longest_episode
        outcome = None
        if self.model.cfg.conditioning == "reward":
            if self.hold_target:
                w = self.initial[slots] / horizon
            else:
                w = average_reward_to_go(self.remaining[slots], self.t[slots], horizon)
            outcome = torch.as_tensor(w, dtype=torch.float32)
        elif self.model.cfg.conditioning == "goal":
            if self.goal is not None:
                outcome = self.goal.expand(len(slots), -1)
            elif goal is not None:
                outcome = torch.as_tensor(goal, dtype=torch.float32)
            else:
                raise SeqrlError("an rvs-g model needs a goal: this env has none, so pass --goal with one value "
                                 "per goal dimension")
        self.t[slots] += 1
        dev = self.model.state_mean.device
        return self.model.act(observation_tensor(obs).to(dev),
                              None if outcome is None else outcome.to(dev)).cpu().numpy()
