"""Decision Transformer rollout policies: a window policy (the paper's evaluation) and a stream policy.

Both command a target return that drops by each reward received (`decrement_target`). The window policy
keeps each env slot's last K steps and recomputes the K-step window at every act(), exactly the
computation the model was trained on. A model trained with an attention band is streamed instead: each
step feeds only the new tokens a_{t-1}, R_t, s_t through a key/value cache, which is as exact and
computes each token once. `dt_policy` picks the one the model supports.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from seqrl.data.targets import decrement_target
from seqrl.models.dt import DecisionTransformer
from seqrl.policies.base import observation_tensor


class DTTargets:
    """Per-slot commanded returns and step counters, shared by both DT policies."""

    def __init__(self, num_envs: int):
        self.t = np.zeros(num_envs, dtype=np.int64)  # [num_envs] steps taken in the current episode
        self.target = np.zeros(num_envs)  # [num_envs] float64: each slot's return still to get

    def reset(self, targets: np.ndarray, slots: np.ndarray) -> None:
        self.t[slots] = 0
        self.target[slots] = targets

    def step(self, last_reward: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
        """Decrement the targets of `slots` by the reward of their previous step (none at a first step).
        -> (first [M] bool, returns-to-go [M] float32)"""
        first = self.t[slots] == 0
        target = self.target[slots]
        self.target[slots] = target = np.where(first, target, decrement_target(target, last_reward))
        return first, torch.from_numpy(target.astype(np.float32))


def all_slots(slots: np.ndarray, num_envs: int) -> bool:
    """True when `slots` is every slot in order: the policies then use views instead of gathers."""
    return len(slots) == num_envs and bool((slots == np.arange(num_envs)).all())


class DTWindowPolicy:
    """Batched DT rollout state: the last K steps of each env slot, kept as shifting tensors. For images the
    window keeps each step's CNN embedding, computed once when the step arrives, instead of its frames."""

    def __init__(self, model: DecisionTransformer, num_envs: int):
        self.model = model.eval()
        self.n = num_envs
        spec, k = model.spec, model.cfg.context_len
        self.embedded = spec.is_image  # the window holds state embeddings [num_envs, K, H], not images
        self.obs = torch.zeros(num_envs, k, model.cfg.embed_dim) if self.embedded else torch.zeros(
            num_envs, k, spec.obs_dim)
        self.actions = torch.zeros((num_envs, k), dtype=torch.int64) if spec.discrete else torch.zeros(
            num_envs, k, spec.act_dim)
        self.rtg = torch.zeros(num_envs, k)
        self.timesteps = torch.zeros(num_envs, k, dtype=torch.int64)
        self.mask = torch.zeros(num_envs, k, dtype=torch.int64)  # 1 = valid
        self.targets = DTTargets(num_envs)

    def buffers(self) -> tuple[torch.Tensor, ...]:
        """The per-slot windows, in the order DecisionTransformer.act takes them."""
        return self.obs, self.actions, self.rtg, self.timesteps, self.mask

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        """Start new episodes in `slots` ([M] indices) with commanded returns `targets` ([M])."""
        slots = np.asarray(slots)
        index = torch.as_tensor(slots)
        for buf in self.buffers():
            buf[index] = 0
        self.targets.reset(targets, slots)

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        """obs [M, *input_shape], last_reward [M] -> actions [M, act_dim] or [M]. DT ignores an env's goal."""
        s = slice(None) if all_slots(slots, self.n) else torch.as_tensor(slots)
        _, rtg = self.targets.step(last_reward, slots)
        for buf in self.buffers():  # the last K steps, shifted by one
            buf[s] = torch.roll(buf[s], -1, dims=1)
        dev = self.model.state_mean.device  # buffers live on the CPU; the model may not
        step = observation_tensor(obs)
        if self.embedded:
            with torch.no_grad():
                step = self.model.embed_states(step.to(dev)).cpu()
        self.obs[s, -1] = step
        self.actions[s, -1] = 0
        self.rtg[s, -1] = rtg
        self.timesteps[s, -1] = torch.as_tensor(self.targets.t[slots])
        self.mask[s, -1] = 1
        action = self.model.act(*(b[s].to(dev) for b in self.buffers()), states_embedded=self.embedded).cpu()
        self.actions[s, -1] = action.to(self.actions.dtype)
        self.targets.t[slots] += 1
        return action.numpy()


class DTStreamPolicy:
    """Batched rollout of a banded DT through a sliding key/value cache; keeps only the previous action.
    Streams the model's weights as they were when the policy was made.

    The slots of each act() hold the cache's leading rows, in order: when the slots stepped change (the last
    episodes of a rollout finish one by one), the cache's rows are reordered once, and every call streams a
    leading block of rows as views instead of gathering them.
    """

    def __init__(self, model: DecisionTransformer, num_envs: int):
        self.model = model.eval()
        self.n = num_envs
        self.stream = model.new_stream(num_envs)
        self.row_slot = np.arange(num_envs)  # [num_envs] the slot whose stream each cache row holds
        spec = model.spec
        self.prev_action = torch.zeros(num_envs, dtype=torch.int64) if spec.discrete else torch.zeros(
            num_envs, spec.act_dim)  # [num_envs, act_dim] or [num_envs]: a_{t-1}
        self.targets = DTTargets(num_envs)

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        """Start new episodes in `slots` ([M] indices) with commanded returns `targets` ([M])."""
        slots = np.asarray(slots)
        self.prev_action[torch.as_tensor(slots)] = 0
        self.stream.cache.clear(np.argsort(self.row_slot)[slots])
        self.targets.reset(targets, slots)

    def lead(self, slots: np.ndarray) -> None:
        """Reorder the cache so that `slots` ([M]) hold its first M rows, in order: the rows the stream steps."""
        m = len(slots)
        if not np.array_equal(self.row_slot[:m], slots):
            order = np.concatenate([slots, self.row_slot[~np.isin(self.row_slot, slots)]])  # [num_envs] new rows' slots
            self.stream.cache.reorder(np.argsort(self.row_slot)[order])
            self.row_slot = order

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        """obs [M, *input_shape], last_reward [M] -> actions [M, act_dim] or [M]. DT ignores an env's goal."""
        slots = np.asarray(slots)
        self.lead(slots)
        every = all_slots(slots, self.n)
        s = slice(None) if every else torch.as_tensor(slots)
        first, rtg = self.targets.step(last_reward, slots)
        prev = self.prev_action if every else self.prev_action.index_select(0, s)
        inputs = (prev, observation_tensor(obs), rtg,
                  torch.from_numpy(self.targets.t[slots]), torch.from_numpy(first))
        dev = self.model.state_mean.device
        if dev.type != "cpu":
            inputs = tuple(x.to(dev) for x in inputs)
        action = self.model.act_streaming(self.stream, *inputs)
        if dev.type != "cpu":
            action = action.cpu()
        self.prev_action[s] = action
        self.targets.t[slots] += 1
        return action.numpy()


def dt_policy(model: DecisionTransformer, num_envs: int) -> DTWindowPolicy | DTStreamPolicy:
    """The stream policy for a banded model, the window policy otherwise."""
    return DTStreamPolicy(model, num_envs) if model.band is not None else DTWindowPolicy(model, num_envs)
