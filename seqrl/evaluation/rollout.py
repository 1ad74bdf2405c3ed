"""Batched episodes: several envs stepped together, every action from one batched policy call.

Discrete observations reach the policy one-hot encoded; goal envs' dict observations are split into
the observation vector and the desired goal. Episode i (0-based, per target) is reset with seed + i on whichever env slot runs it, so returns do
not depend on the number of envs, and every env runs its share of episodes to the end (no bias
toward short episodes). Only slots with an unfinished episode are stepped and fed to the policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from seqrl.envs import make_env, split_observation
from seqrl.evaluation.policy import Policy


@dataclass
class RolloutResult:
    returns: list[float]  # [episodes], in episode order
    lengths: list[int]
    episodes: Optional[list[dict[str, np.ndarray]]] = None  # recorded transitions (record=True)
    frames: list[np.ndarray] = field(default_factory=list)  # RGB frames of episode 0 (render=True)
    successes: Optional[list[bool]] = None  # per episode, where the env reports info["success"]
    env_step_seconds: float = 0.0  # wall time inside env.step / env.reset
    total_seconds: float = 0.0


def rollout(policy: Policy, env_id: str, episodes: int, target: float = 0.0, num_envs: int = 8, seed: int = 0,
            env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
            record: bool = False, render: bool = False) -> RolloutResult:
    """Run `episodes` episodes commanded with `target`; returns per-episode returns (episode order)."""
    import time

    t_start = time.perf_counter()
    num_envs = max(1, min(num_envs, episodes))
    envs = [make_env(env_id, env_kwargs, max_episode_steps, render_mode="rgb_array" if render and i == 0 else None)
            for i in range(num_envs)]
    env_time = 0.0
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    traj: list[Optional[dict[str, list]]] = [None] * episodes
    frames: list[np.ndarray] = []
    episode_of = np.full(num_envs, -1)  # episode index each slot is running (-1: idle)
    obs: list = [None] * num_envs  # (observation, achieved_goal, desired_goal) per slot
    success: Optional[np.ndarray] = None
    last_reward = np.zeros(num_envs)
    next_episode = 0

    def start(slots: list[int]) -> None:
        nonlocal next_episode, env_time
        for slot in slots:
            if next_episode >= episodes:
                episode_of[slot] = -1
                continue
            episode_of[slot] = next_episode
            t0 = time.perf_counter()
            raw, _ = envs[slot].reset(seed=seed + next_episode)
            obs[slot] = split_observation(raw, envs[slot].observation_space)
            env_time += time.perf_counter() - t0
            if record:
                traj[next_episode] = {k: [] for k in RECORDED}
            if render and next_episode == 0:
                frames.append(_render(envs[slot]))
            next_episode += 1
        started = [s for s in slots if episode_of[s] >= 0]
        if started:
            policy.reset(np.full(len(started), float(target)), np.array(started), episodes=episode_of[started])
            last_reward[started] = 0.0

    start(list(range(num_envs)))
    while (episode_of >= 0).any():
        slots = np.flatnonzero(episode_of >= 0)
        goals = np.stack([obs[s][2] for s in slots]) if obs[slots[0]][2] is not None else None
        actions = policy.act(np.stack([obs[s][0] for s in slots]), last_reward[slots], slots, goal=goals)
        finished = []
        for j, slot in enumerate(slots):
            ep = episode_of[slot]
            t0 = time.perf_counter()
            next_obs, reward, terminated, truncated, info = envs[slot].step(actions[j])
            env_time += time.perf_counter() - t0
            returns[ep] += reward
            lengths[ep] += 1
            if "success" in info:
                success = np.zeros(episodes, bool) if success is None else success
                success[ep] |= bool(info["success"])
            if record:
                rec = traj[ep]
                rec["observations"].append(obs[slot][0])
                rec["actions"].append(actions[j])
                rec["rewards"].append(reward)
                rec["terminations"].append(terminated)
                rec["truncations"].append(truncated and not terminated)
                if obs[slot][2] is not None:
                    rec["achieved_goal"].append(obs[slot][1])
                    rec["desired_goal"].append(obs[slot][2])
            if render and ep == 0:
                frames.append(_render(envs[slot]))
            obs[slot] = split_observation(next_obs, envs[slot].observation_space)
            last_reward[slot] = reward
            if terminated or truncated:
                finished.append(int(slot))
        if finished:
            start(finished)
    for env in envs:
        env.close()
    recorded = None
    if record:
        recorded = [{k: (np.asarray(v, np.float32) if k == "rewards" else np.asarray(v) if k in (
            "terminations", "truncations") else np.stack(v)) for k, v in t.items() if v} for t in traj]
    return RolloutResult(returns=returns.tolist(), lengths=lengths.tolist(), episodes=recorded, frames=frames,
                         successes=None if success is None else success.tolist(), env_step_seconds=env_time,
                         total_seconds=time.perf_counter() - t_start)


RECORDED = ("observations", "actions", "rewards", "terminations", "truncations", "achieved_goal", "desired_goal")


def _render(env: Any) -> Optional[np.ndarray]:
    """An RGB frame, or None where rendering does not work on this machine."""
    try:
        return env.render()
    except Exception:  # no OpenGL context, missing renderer: video is optional
        return None
