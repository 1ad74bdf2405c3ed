"""Scripted experts for `seqrl collect`: controllers that read the env's observation (and goal), or, for the
pixel envs, the env's internal state (track geometry, the Atari RAM).

Each factory takes the rollout's envs (one per slot) and returns controller(obs [M, ...], goal [M, goal_dim]
or None, gain, slots [M]) -> actions [M, act_dim] (or [M] ints). `gain` scales the proportional gain: above 1
the controller over-drives the joints, a deterministic lower-quality behaviour, like an early training
checkpoint.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional

import numpy as np

from seqrl.envs.pixels import PIXEL_DOT_SPEED
from seqrl.errors import SeqrlError

REACHER_LINKS = (0.1, 0.11)  # shoulder to elbow, elbow to fingertip
REACHER_KP, REACHER_KD = 0.5, 0.1  # PD gains on the joint-angle error and the joint velocities
MAZE_KP, MAZE_KD = 10.0, 1.0  # PD gains toward the next waypoint
CAR_LOOKAHEAD = 6  # track points ahead of the nearest one that the car steers toward (pure pursuit)
CAR_STEER_GAIN = 2.0  # steering per radian of heading error to the look-ahead point
CAR_CURVE_AHEAD = 15  # track points ahead where the heading change is measured
CAR_SHARP_TURN = 0.5  # heading change (radians) above which the car slows to CAR_CURVE_SPEED
CAR_TOP_SPEED, CAR_CURVE_SPEED = 80.0, 35.0  # target speeds (Box2D units) on straights and in sharp turns
CAR_GAS, CAR_BRAKE, CAR_BRAKE_MARGIN = 0.5, 0.4, 10.0  # pedal levels; brake above the target speed + margin
BREAKOUT_RAM = {"ball_x": 99, "ball_y": 101, "paddle_x": 72}  # RAM addresses of the positions
BREAKOUT_OFFSET, BREAKOUT_DEADBAND = 10, 2  # paddle x + offset is aligned with the ball's x, within the deadband
BREAKOUT_ACTIONS = {"noop": 0, "fire": 1, "right": 2, "left": 3}  # the minimal action set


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

    def __init__(self, envs: list[Any]):
        self.maze = envs[0].unwrapped.maze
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

    def __call__(self, obs: np.ndarray, goal: Optional[np.ndarray] = None, gain: float = 1.0,
                 slots: Optional[np.ndarray] = None) -> np.ndarray:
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


def reacher_factory(envs: list[Any]) -> Callable[..., np.ndarray]:
    return lambda obs, goal=None, gain=1.0, slots=None: reacher_expert(obs, gain)


def car_racing_action(car_env: Any) -> np.ndarray:
    """CarRacing: pure pursuit of the track point CAR_LOOKAHEAD ahead of the nearest one, at a target speed
    that drops before sharp turns. Reads the track and the car's hull from the (unwrapped) env.  -> [3]"""
    track = np.array([(t[2], t[3]) for t in car_env.track])  # [P, 2] centre line
    hull = car_env.car.hull
    pos = np.array(hull.position)
    forward, right = np.array(hull.GetWorldVector((0, 1))), np.array(hull.GetWorldVector((1, 0)))
    nearest = int(np.argmin(((track - pos) ** 2).sum(1)))
    to_target = track[(nearest + CAR_LOOKAHEAD) % len(track)] - pos
    steer = np.clip(CAR_STEER_GAIN * math.atan2(float(to_target @ right), float(to_target @ forward)), -1, 1)
    here, ahead = (track[(nearest + k + 1) % len(track)] - track[(nearest + k) % len(track)]
                   for k in (0, CAR_CURVE_AHEAD))
    turn = abs(math.atan2(here[0] * ahead[1] - here[1] * ahead[0], float(here @ ahead)))
    target = CAR_CURVE_SPEED if turn > CAR_SHARP_TURN else CAR_TOP_SPEED
    speed = float(np.linalg.norm(hull.linearVelocity))
    return np.array([steer, CAR_GAS if speed < target else 0.0,
                     CAR_BRAKE if speed > target + CAR_BRAKE_MARGIN else 0.0], np.float32)


def breakout_action(ram: np.ndarray) -> int:
    """Breakout: serve when no ball is in play, else move the paddle under the ball (positions from RAM)."""
    ball_x, ball_y, paddle_x = (int(ram[BREAKOUT_RAM[k]]) for k in ("ball_x", "ball_y", "paddle_x"))
    if ball_y == 0:
        return BREAKOUT_ACTIONS["fire"]
    error = paddle_x + BREAKOUT_OFFSET - ball_x
    return BREAKOUT_ACTIONS["left" if error > BREAKOUT_DEADBAND else "right" if error < -BREAKOUT_DEADBAND else "noop"]


def car_racing_factory(envs: list[Any]) -> Callable[..., np.ndarray]:
    return lambda obs, goal=None, gain=1.0, slots=None: np.stack(
        [car_racing_action(envs[int(s)].unwrapped) for s in slots])


def breakout_factory(envs: list[Any]) -> Callable[..., np.ndarray]:
    return lambda obs, goal=None, gain=1.0, slots=None: np.array(
        [breakout_action(envs[int(s)].unwrapped.ale.getRAM()) for s in slots])


def pixel_dot_factory(envs: list[Any]) -> Callable[..., np.ndarray]:
    """PixelDot: move the dot toward the centre (discrete: stay once within half a move of it)."""
    def controller(obs: np.ndarray, goal: Any = None, gain: float = 1.0, slots: Any = None) -> np.ndarray:
        dots = [envs[int(s)].unwrapped for s in slots]
        error = np.array([0.5 - d.position for d in dots]) / PIXEL_DOT_SPEED  # [M] in moves
        if dots[0].continuous:
            return np.clip(gain * error, -1, 1).astype(np.float32)[:, None]
        return np.where(error > 0.5, 2, np.where(error < -0.5, 0, 1))  # right, left, stay
    return controller


# env id -> factory(envs) -> controller(obs, goal [M, goal_dim] or None, gain, slots [M]) -> actions [M, ...]
EXPERTS: dict[str, Callable[[list[Any]], Callable[..., np.ndarray]]] = {
    "Reacher-v5": reacher_factory, "Reacher-v4": reacher_factory,
    **{f"PointMaze_{m}-v3": PointMazeExpert for m in ("UMaze", "Open", "Medium", "Large")},
    "seqrl/CarRacing-v0": car_racing_factory, "seqrl/Breakout-v0": breakout_factory,
    "seqrl/PixelDot-v0": pixel_dot_factory,
}
