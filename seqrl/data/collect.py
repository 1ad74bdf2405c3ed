"""Behaviour policies for `seqrl collect`: random, scripted experts, noisy experts, saved seqrl models.

All implement the evaluation Policy interface, so collection is a recorded rollout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from seqrl.data.episodes import Episodes
from seqrl.data.importers import complete_metadata
from seqrl.envs import env_max_steps, is_goal_env, make_env, observation_space, space_to_json
from seqrl.errors import SeqrlError
from seqrl.evaluation.rollout import rollout


def reacher_expert(obs: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Reacher-v5: two-link inverse kinematics to the target, then a PD controller on the joint angles.

    obs [M, 10]: cos q (2), sin q (2), target xy (2), joint velocities (2), fingertip - target xy (2).
    Links: 0.1 (shoulder to elbow) and 0.11 (elbow to fingertip). `gain` scales the proportional
    gain: above 1 the joints are over-driven and oscillate, a deterministic lower-quality controller
    (x2: about -9, x4: -18, x8: -40), like an early training checkpoint.
    """
    l1, l2 = 0.1, 0.11
    q = np.arctan2(obs[:, 2:4], obs[:, 0:2])  # [M, 2]
    x, y = obs[:, 4], obs[:, 5]
    c2 = np.clip((x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    best = None
    for sign in (1.0, -1.0):  # both elbow solutions; keep the one nearer the current elbow angle
        q2 = sign * np.arccos(c2)
        q1 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
        cand = np.stack([q1, q2], axis=1)
        err = np.angle(np.exp(1j * (cand - q)))  # wrapped to [-pi, pi]
        cost = np.abs(err[:, 1])
        best = (err, cost) if best is None else (np.where((cost < best[1])[:, None], err, best[0]),
                                                 np.minimum(cost, best[1]))
    torque = gain * 0.5 * best[0] - 0.1 * obs[:, 6:8]  # at gain 1: return -4.6 (random: -43)
    return np.clip(torque, -1.0, 1.0).astype(np.float32)


class PointMazeExpert:
    """PointMaze: breadth-first search over the maze grid to the goal's cell, then a PD controller toward
    the centre of the next cell on the path (toward the goal itself in the goal's cell).

    obs [M, 4]: x, y, vx, vy; goal [M, 2]. `gain` scales the proportional gain.
    """

    def __init__(self, env: Any):
        self.maze = env.unwrapped.maze
        self.grid = np.asarray(self.maze.maze_map)

    def _next_cell(self, start: tuple[int, int], goal: tuple[int, int]) -> tuple[int, int]:
        if start == goal:
            return goal
        prev = {start: start}
        frontier = [start]
        while frontier and goal not in prev:
            nxt = []
            for r, c in frontier:
                for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    cell = (r + dr, c + dc)
                    if cell not in prev and 0 <= cell[0] < self.grid.shape[0] and 0 <= cell[1] < self.grid.shape[1] \
                            and self.grid[cell] != 1:
                        prev[cell] = (r, c)
                        nxt.append(cell)
            frontier = nxt
        if goal not in prev:
            return goal
        cell = goal
        while prev[cell] != start:
            cell = prev[cell]
        return cell

    def __call__(self, obs: np.ndarray, goal: Optional[np.ndarray] = None, gain: float = 1.0) -> np.ndarray:
        if goal is None:
            raise SeqrlError("the PointMaze expert needs the env's desired goal")
        actions = np.zeros((len(obs), 2), np.float32)
        for i, (o, g) in enumerate(zip(obs, goal)):
            pos, vel = o[:2], o[2:4]
            here = tuple(int(v) for v in self.maze.cell_xy_to_rowcol(pos))
            there = tuple(int(v) for v in self.maze.cell_xy_to_rowcol(g))
            cell = self._next_cell(here, there)
            waypoint = g if cell == there else np.asarray(self.maze.cell_rowcol_to_xy(np.array(cell)))
            actions[i] = np.clip(gain * 10.0 * (waypoint - pos) - 1.0 * vel, -1.0, 1.0)
        return actions


def reacher_factory(env: Any) -> Callable[..., np.ndarray]:
    return lambda obs, goal=None, gain=1.0: reacher_expert(obs, gain)


# env id -> factory(env) -> controller(obs [M, obs_dim], goal [M, goal_dim] or None, gain) -> actions [M, act_dim]
EXPERTS: dict[str, Callable[[Any], Callable[..., np.ndarray]]] = {
    "Reacher-v5": reacher_factory, "Reacher-v4": reacher_factory,
    **{f"PointMaze_{m}-v3": PointMazeExpert for m in ("UMaze", "Open", "Medium", "Large")},
}


class EpisodeSeeded:
    """Per-slot generators reseeded from (seed, episode index) at each reset, so collected data does not
    depend on --num-envs or on the order in which slots finish."""

    def __init__(self, seed: int):
        self.seed = seed
        self.rngs: dict[int, np.random.Generator] = {}

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        for j, slot in enumerate(slots):
            ep = int(episodes[j]) if episodes is not None else int(slot)
            self.rngs[int(slot)] = np.random.default_rng([self.seed, ep])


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
    """A scripted controller, optionally with Gaussian action noise of std `noise` clipped to the bounds."""

    def __init__(self, controller: Callable[..., np.ndarray], action_space: Any, noise: float, seed: int,
                 gain: float = 1.0):
        super().__init__(seed)
        self.controller, self.noise, self.gain = controller, noise, gain
        self.low, self.high = action_space.low, action_space.high

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        a = self.controller(obs, goal=goal, gain=self.gain)
        if self.noise > 0:
            a = a + np.stack([self.rngs[int(s)].normal(0.0, self.noise, size=a.shape[1:]) for s in slots])
        return np.clip(a, self.low, self.high).astype(np.float32)


def make_behaviour_policy(spec: str, env_id: str, env: Any, seed: int, num_envs: int,
                          target: Optional[float], expert_gain: float = 1.0) -> tuple[Any, float]:
    """Parse --policy into (policy, target to command)."""
    kind, _, arg = spec.partition(":")
    if kind == "random" and not arg:
        return RandomPolicy(env.action_space, seed), 0.0
    if kind == "expert":
        if env_id not in EXPERTS:
            raise SeqrlError(f"no scripted expert for {env_id}; experts exist for {', '.join(EXPERTS)}")
        try:
            noise = float(arg) if arg else 0.0
        except ValueError:
            raise SeqrlError(f"--policy expert:NOISE_STD needs a number, got {arg!r}") from None
        if noise < 0:
            raise SeqrlError(f"--policy expert:NOISE_STD must be >= 0, got {noise}")
        if expert_gain <= 0:
            raise SeqrlError(f"--expert-gain must be > 0, got {expert_gain}")
        return ScriptedPolicy(EXPERTS[env_id](env), env.action_space, noise, seed, expert_gain), 0.0
    if kind == "model" and arg:
        from seqrl.heads import make_policy
        from seqrl.hub import from_pretrained

        model = from_pretrained(arg)
        return make_policy(model, num_envs), target if target is not None else model.spec.return_max
    raise SeqrlError(f"unknown --policy {spec!r}; use random, expert, expert:NOISE_STD or model:DIR")


def collect(env_id: str, policy_spec: str, episodes: int, out: Optional[str] = None, seed: int = 0, num_envs: int = 8,
            env_kwargs: Optional[dict[str, Any]] = None, target: Optional[float] = None,
            max_episode_steps: Optional[int] = None, expert_gain: float = 1.0) -> tuple[Path, Episodes]:
    """Roll out a behaviour policy and save the episodes as a seqrl dataset."""
    if episodes <= 0:
        raise SeqrlError(f"--episodes must be > 0; got {episodes}")
    out_path = Path(out) if out else Path("data") / f"{env_id.replace('/', '_')}-{policy_spec.replace(':', '-').replace('/', '_')}"
    if out_path.exists():
        raise SeqrlError(f"{out_path} already exists; choose another --out or remove it")
    env = make_env(env_id, env_kwargs, max_episode_steps)
    policy, cmd_target = make_behaviour_policy(policy_spec, env_id, env, seed, num_envs, target, expert_gain)
    res = rollout(policy, env_id, episodes, target=cmd_target, num_envs=num_envs, seed=seed, env_kwargs=env_kwargs,
                  max_episode_steps=max_episode_steps, record=True)
    md = complete_metadata({"env_id": env_id, "env_kwargs": dict(env_kwargs or {}),
                            "observation_space": space_to_json(observation_space(env)),
                            "action_space": space_to_json(env.action_space),
                            "max_episode_steps": max_episode_steps or env_max_steps(env),
                            "source": f"seqrl collect --policy {policy_spec} --seed {seed}"
                            + (f" --expert-gain {expert_gain:g}" if expert_gain != 1.0 else ""),
                            "format": "seqrl"}, None)
    if is_goal_env(env):
        md["goal_space"] = space_to_json(env.observation_space["desired_goal"])
    env.close()
    data = Episodes(res.episodes or [], md)
    data.save(out_path)
    return out_path, data
