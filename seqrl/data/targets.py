"""Pure functions that turn rewards into conditioning targets.

All take raw rewards; scaling is the model's business. Flat variants work on many episodes laid end
to end (`starts`/`ends` index the flat arrays) without a Python loop over episodes.
"""

from __future__ import annotations

import numpy as np


def returns_to_go(rewards: np.ndarray) -> np.ndarray:
    """R_t = sum_{t' >= t} r_t' for one episode.  rewards: [T] -> [T] (float64)."""
    return np.cumsum(np.asarray(rewards, dtype=np.float64)[::-1])[::-1].copy()


def flat_returns_to_go(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Returns-to-go of episodes laid end to end.

    rewards: [N] flat rewards; ends: [E] exclusive end index of each episode (the last equals N).
    Returns [N] float64 with each episode's sum restarted at its end.
    """
    r = np.asarray(rewards, dtype=np.float64)
    suffix = np.concatenate([np.cumsum(r[::-1])[::-1], [0.0]])  # suffix[i] = sum r[i:]
    episode_of = np.repeat(np.arange(len(ends)), np.diff(np.concatenate([[0], ends])))
    return suffix[:-1] - suffix[ends[episode_of]]


def flat_discounted_values(rewards: np.ndarray, ends: np.ndarray, discount: float) -> np.ndarray:
    """The Trajectory Transformer's value: V_t = sum_{t' > t} discount^(t' - t - 1) r_t' (from the NEXT step on).

    rewards: [N] flat rewards of episodes laid end to end; ends: [E] exclusive episode ends. The last
    step of each episode has value 0. Returns [N] float64.
    """
    r = np.asarray(rewards, dtype=np.float64)
    out = np.zeros(len(r))
    is_last = np.zeros(len(r), dtype=bool)
    is_last[np.asarray(ends) - 1] = True
    v = 0.0
    for i in range(len(r) - 1, -1, -1):  # one backward pass; the recursion has no closed vector form
        v = 0.0 if is_last[i] else r[i + 1] + discount * v
        out[i] = v
    return out


def decrement_target(target: np.ndarray, reward: np.ndarray) -> np.ndarray:
    """The return still to collect after receiving `reward`: R_{t+1} = R_t - r_t.  [N] -> [N]."""
    return np.asarray(target, dtype=np.float64) - np.asarray(reward, dtype=np.float64)


def average_reward_to_go(returns_to_go, timesteps, horizon: int):
    """RvS-R's outcome: w_t = R_t / (H - t), the reward still to come per remaining step of a horizon H.

    returns_to_go, timesteps: [...] numpy arrays or torch tensors of one shape; steps at or past H divide by 1.
    """
    return returns_to_go / (horizon - timesteps).clip(min=1)


def hindsight_goal_indices(index: np.ndarray, episode_end: np.ndarray, u: np.ndarray) -> np.ndarray:
    """RvS-G relabelling: a goal step drawn uniformly from the same episode's future, [index, end - 1].

    index: [B] flat step; episode_end: [B] exclusive end of its episode; u: [B] uniform in [0, 1).
    """
    span = np.asarray(episode_end) - np.asarray(index)
    return np.asarray(index) + np.minimum(np.floor(np.asarray(u) * span).astype(np.int64), span - 1)


def top_percent_episodes(returns: np.ndarray, percent: float) -> np.ndarray:
    """Indices of the best `percent`% episodes by return (at least one), for filtered BC.  [E] -> [M]"""
    k = max(1, int(np.ceil(len(returns) * percent / 100.0)))
    return np.sort(np.argsort(-np.asarray(returns), kind="stable")[:k])
