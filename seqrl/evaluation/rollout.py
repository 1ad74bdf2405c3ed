"""Batched episodes: several envs stepped together, every action from one batched policy call.

Discrete observations reach the policy one-hot encoded; goal envs' dict observations are split into
the observation vector and the desired goal; images reach it as uint8 (frame stacks whole, while a
recording keeps only each stack's newest frame, which the data pipeline restacks by index). Episode i
(0-based, per target) is reset with seed + i on whichever env slot runs it, so returns do not depend on
the number of envs, and every env runs its share of episodes to the end (no bias toward short episodes).
Only slots with an unfinished episode are stepped and fed to the policy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from seqrl.envs import make_env, split_observation
from seqrl.envs.pixels import frame_stack_of
from seqrl.evaluation.progress import Progress
from seqrl.policies.base import Policy

RECORDED = ("observations", "actions", "rewards", "terminations", "truncations", "achieved_goal", "desired_goal")
FINAL = "final_observation"


@dataclass
class RolloutResult:
    returns: list[float]  # [episodes], in episode order
    lengths: list[int]  # [episodes]
    episodes: Optional[list[dict[str, np.ndarray]]] = None  # recorded transitions (record=True)
    frames: list[np.ndarray] = field(default_factory=list)  # RGB frames of episode 0 (render=True)
    successes: Optional[list[bool]] = None  # per episode, where the env reports info["success"]
    env_step_seconds: float = 0.0  # wall time inside env.step / env.reset
    total_seconds: float = 0.0


class Recorder:
    """Each episode's transitions in the dataset schema (seqrl.data.episodes)."""

    def __init__(self, episodes: int, frame_stack: int = 1):
        self.traj: list[dict[str, list]] = [{k: [] for k in RECORDED} for _ in range(episodes)]
        self.frame_stack = frame_stack  # > 1: observations are stacks [frame_stack, *frame]; store the newest
        self.final: list[Optional[np.ndarray]] = [None] * episodes  # the observation after each last step

    def add(self, episode: int, obs: tuple, action: np.ndarray, reward: float, terminated: bool,
            truncated: bool) -> None:
        """obs: (observation, achieved_goal, desired_goal) the action was taken in."""
        rec = self.traj[episode]
        rec["observations"].append(obs[0][-1] if self.frame_stack > 1 else obs[0])
        rec["actions"].append(action)
        rec["rewards"].append(reward)
        rec["terminations"].append(terminated)
        rec["truncations"].append(truncated and not terminated)
        if obs[2] is not None:
            rec["achieved_goal"].append(obs[1])
            rec["desired_goal"].append(obs[2])

    def finish(self, episode: int, obs: tuple) -> None:
        """obs: (observation, achieved_goal, desired_goal) after the episode's last step."""
        self.final[episode] = obs[0][-1] if self.frame_stack > 1 else obs[0]  # float32 vector or uint8 frame

    def episodes(self) -> list[dict[str, np.ndarray]]:
        out = []
        for t, final in zip(self.traj, self.final):
            ep = {k: (np.asarray(v, np.float32) if k == "rewards" else np.asarray(v) if k in (
                "terminations", "truncations") else np.stack(v)) for k, v in t.items() if v}
            out.append({**ep, FINAL: final} if final is not None else ep)
        return out


class EnvSlots:
    """num_envs envs, each running one episode at a time, handed out in episode order."""

    def __init__(self, env_id: str, num_envs: int, episodes: int, seed: int, env_kwargs: Optional[dict[str, Any]],
                 max_episode_steps: Optional[int], render: bool):
        self.envs = [make_env(env_id, env_kwargs, max_episode_steps,
                              render_mode="rgb_array" if render and i == 0 else None) for i in range(num_envs)]
        self.spaces = [env.observation_space for env in self.envs]  # read once: wrappers forward the attribute
        self.frame_stack = frame_stack_of(self.envs[0])
        self.episodes, self.seed, self.render = episodes, seed, render
        self.episode_of = np.full(num_envs, -1)  # [num_envs] episode each slot is running (-1: idle)
        self.obs: list = [None] * num_envs  # (observation, achieved_goal, desired_goal) per slot
        self.next_episode = 0
        self.env_seconds = 0.0
        self.frames: list[Optional[np.ndarray]] = []

    def start(self, slots: list[int]) -> list[int]:
        """Reset `slots` with the next episodes (a slot stays idle once all have started); -> the started slots."""
        started = []
        for slot in slots:
            if self.next_episode >= self.episodes:
                self.episode_of[slot] = -1
                continue
            self.episode_of[slot] = self.next_episode
            t0 = time.perf_counter()
            raw, _ = self.envs[slot].reset(seed=self.seed + self.next_episode)
            self.obs[slot] = split_observation(raw, self.spaces[slot])
            self.env_seconds += time.perf_counter() - t0
            if self.render and self.next_episode == 0:
                self.frames.append(render_frame(self.envs[slot]))
            self.next_episode += 1
            started.append(slot)
        return started

    def step(self, slot: int, action: np.ndarray) -> tuple[float, bool, bool, dict]:
        t0 = time.perf_counter()
        next_obs, reward, terminated, truncated, info = self.envs[slot].step(action)
        self.env_seconds += time.perf_counter() - t0
        if self.render and self.episode_of[slot] == 0:
            self.frames.append(render_frame(self.envs[slot]))
        self.obs[slot] = split_observation(next_obs, self.spaces[slot])
        return float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        for env in self.envs:
            env.close()


def rollout(policy: Policy, env_id: str, episodes: int, target: float = 0.0, num_envs: int = 8, seed: int = 0,
            env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
            record: bool = False, render: bool = False, progress: Optional[str] = None,
            envs: Optional[EnvSlots] = None) -> RolloutResult:
    """Run `episodes` episodes commanded with `target`; returns per-episode returns (episode order).
    progress: a label to report episodes done on stderr under (None: silent). envs: slots made by the caller
    (for a policy that reads their state, e.g. a scripted expert); default: made here from the arguments."""
    t_start = time.perf_counter()
    envs = envs or EnvSlots(env_id, rollout_envs(num_envs, episodes), episodes, seed, env_kwargs, max_episode_steps,
                            render)
    num_envs = len(envs.envs)
    recorder = Recorder(episodes, envs.frame_stack) if record else None
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    success: Optional[np.ndarray] = None
    last_reward = np.zeros(num_envs)
    shown = Progress(episodes, progress or "", enabled=progress is not None)

    def begin(slots: list[int]) -> None:
        started = envs.start(slots)
        if started:
            policy.reset(np.full(len(started), float(target)), np.array(started), episodes=envs.episode_of[started])
            last_reward[started] = 0.0

    begin(list(range(num_envs)))
    while (envs.episode_of >= 0).any():
        slots = np.flatnonzero(envs.episode_of >= 0)
        goals = np.stack([envs.obs[s][2] for s in slots]) if envs.obs[slots[0]][2] is not None else None
        actions = policy.act(np.stack([envs.obs[s][0] for s in slots]), last_reward[slots], slots, goal=goals)
        finished = []
        for j, slot in enumerate(slots):
            ep, obs = envs.episode_of[slot], envs.obs[slot]
            reward, terminated, truncated, info = envs.step(slot, actions[j])
            returns[ep] += reward
            lengths[ep] += 1
            if "success" in info:
                success = np.zeros(episodes, bool) if success is None else success
                success[ep] |= bool(info["success"])
            if recorder is not None:
                recorder.add(ep, obs, actions[j], reward, terminated, truncated)
            last_reward[slot] = reward
            if terminated or truncated:
                if recorder is not None:
                    recorder.finish(ep, envs.obs[slot])
                finished.append(int(slot))
        shown.step(len(slots), len(finished))
        if finished:
            begin(finished)
    shown.close()
    envs.close()
    return RolloutResult(returns=returns.tolist(), lengths=lengths.tolist(),
                         episodes=None if recorder is None else recorder.episodes(), frames=envs.frames,
                         successes=None if success is None else success.tolist(), env_step_seconds=envs.env_seconds,
                         total_seconds=time.perf_counter() - t_start)


def rollout_envs(num_envs: int, episodes: int) -> int:
    """Env slots a rollout of `episodes` uses: num_envs, but no more than there are episodes."""
    return max(1, min(num_envs, episodes))


def render_frame(env: Any) -> Optional[np.ndarray]:
    """An RGB frame, or None where rendering does not work on this machine."""
    try:
        return env.render()
    except Exception:  # no OpenGL context, missing renderer: video is optional
        return None
