"""Scripted experts for `seqrl collect`: controllers that read the env's observation (and goal).

Each factory takes the env and returns controller(obs [M, obs_dim], goal [M, goal_dim] or None, gain)
-> actions [M, act_dim]. `gain` scales the proportional gain: above 1 the controller over-drives the
joints, a deterministic lower-quality behaviour, like an early training checkpoint.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from seqrl.errors import SeqrlError

REACHER_LINKS = (0.1, 0.11)  # shoulder to elbow, elbow to fingertip
REACHER_KP, REACHER_KD = 0.5, 0.1  # PD gains on the joint-angle error and the joint velocities
MAZE_KP, MAZE_KD = 10.0, 1.0  # PD gains toward the next waypoint


def reacher_expert(obs: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Reacher-v5: two-link inverse kinematics to the target, then a PD controller on the joint angles.

    obs [M, 10]: cos q (2), sin q (2), target xy (2), joint velocities (2), fingertip - target xy (2).
    Links: 0.1 (shoulder to elbow) and 0.11 (elbow to fingertip). `gain` scales the proportional
    gain: above 1 the joints are over-driven and oscillate, a deterministic lower-quality controller
    (x2: about -9, x4: -18, x8: -40), like an early training checkpoint.
    """
    l1, l2 = REACHER_LINKS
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
    torque = gain * REACHER_KP * best[0] - REACHER_KD * obs[:, 6:8]  # at gain 1: return -4.6 (random: -43)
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
            actions[i] = np.clip(gain * MAZE_KP * (waypoint - pos) - MAZE_KD * vel, -1.0, 1.0)
        return actions


def reacher_factory(env: Any) -> Callable[..., np.ndarray]:
    return lambda obs, goal=None, gain=1.0: reacher_expert(obs, gain)


# env id -> factory(env) -> controller(obs [M, obs_dim], goal [M, goal_dim] or None, gain) -> actions [M, act_dim]
EXPERTS: dict[str, Callable[[Any], Callable[..., np.ndarray]]] = {
    "Reacher-v5": reacher_factory, "Reacher-v4": reacher_factory,
    **{f"PointMaze_{m}-v3": PointMazeExpert for m in ("UMaze", "Open", "Medium", "Large")},
}
