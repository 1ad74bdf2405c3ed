"""Small stochastic MDPs for diagnosing return conditioning, with exact transition tables.

Both expose `P[s][a] = [(prob, next_s, reward, terminated), ...]` (gymnasium's toy-text layout) and
`initial_state_distrib`; `step` samples from `P` with `self.np_random`, so the table and the dynamics
cannot disagree.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

from seqrl.errors import SeqrlError

Outcomes = list[tuple[float, int, float, bool]]


class TabularEnv(gym.Env):
    """A discrete MDP given by P and an initial distribution; observations are state indices."""

    metadata = {"render_modes": []}
    P: dict[int, dict[int, Outcomes]]
    initial_state_distrib: np.ndarray

    def _setup(self, num_states: int, num_actions: int) -> None:
        self.observation_space = gym.spaces.Discrete(num_states)
        self.action_space = gym.spaces.Discrete(num_actions)
        self.s = 0

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        self.s = int(self.np_random.choice(len(self.initial_state_distrib), p=self.initial_state_distrib))
        return self.s, {}

    def step(self, action: Any):
        outcomes = self.P[self.s][int(action)]
        i = int(self.np_random.choice(len(outcomes), p=[o[0] for o in outcomes]))
        _, self.s, reward, terminated = outcomes[i]
        return self.s, float(reward), bool(terminated), False, {"outcome": i}


DEFAULT_ARMS = [[[0.1, 10.0], [0.9, -5.0]], [[1.0, 1.0]]]


class GambleEnv(TabularEnv):
    """One decision: pick an arm, receive one of its rewards, done.

    `arms`: a list of arms, each a list of [probability, reward] outcomes. The default has a gamble
    (+10 with probability 0.1, else -5: expected -3.5) and a sure +1, the optimum in expectation; every
    return above 1 in the data comes from the gamble, by luck.
    """

    def __init__(self, arms: Optional[list] = None):
        arms = DEFAULT_ARMS if arms is None else arms
        if not isinstance(arms, list) or not arms:
            raise SeqrlError("arms must be a non-empty list of arms, each a list of [probability, reward]")
        for i, arm in enumerate(arms):
            try:
                probs = [float(p) for p, _ in arm]
                [float(r) for _, r in arm]
            except (TypeError, ValueError):
                raise SeqrlError(f"arm {i} must be a list of [probability, reward] pairs; got {arm!r}") from None
            if min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
                raise SeqrlError(f"arm {i}: outcome probabilities must be >= 0 and sum to 1; got {probs}")
        self.arms = [[(float(p), float(r)) for p, r in arm] for arm in arms]
        # state 0 decides; state 1 is the absorbing end
        self.P = {0: {a: [(p, 1, r, True) for p, r in arm] for a, arm in enumerate(self.arms)},
                  1: {a: [(1.0, 1, 0.0, True)] for a in range(len(self.arms))}}
        self.initial_state_distrib = np.array([1.0, 0.0])
        self._setup(2, len(self.arms))


class GridworldEnv(TabularEnv):
    """Russell & Norvig's 4x3 grid: wall at (2,2), +1 at (4,3), -1 at (4,2), start (1,1).

    The intended move happens with probability 1 - slip, each perpendicular move with slip / 2; moving
    into the wall or the edge stays put. Every step costs `living_reward`; entering a terminal pays its
    value instead. States are numbered over (x, y), x = 1..4, y = 1..3, row by row from the bottom, with
    the wall left out (11 states). Actions: 0 up, 1 right, 2 down, 3 left.
    """

    MOVES = {0: (0, 1), 1: (1, 0), 2: (0, -1), 3: (-1, 0)}
    TERMINALS = {(4, 3): 1.0, (4, 2): -1.0}
    WALL = (2, 2)

    def __init__(self, slip: float = 0.2, living_reward: float = -0.03):
        if not 0 <= slip <= 1:
            raise SeqrlError(f"slip must be in [0, 1]; got {slip}")
        self.slip, self.living_reward = float(slip), float(living_reward)
        self.cells = [(x, y) for y in range(1, 4) for x in range(1, 5) if (x, y) != self.WALL]
        self.index = {c: i for i, c in enumerate(self.cells)}
        self.P = {}
        for s, cell in enumerate(self.cells):
            self.P[s] = {}
            for a in range(4):
                if cell in self.TERMINALS:
                    self.P[s][a] = [(1.0, s, 0.0, True)]
                    continue
                outcomes: dict[int, float] = {}
                for move, p in ((a, 1 - slip), ((a + 1) % 4, slip / 2), ((a + 3) % 4, slip / 2)):
                    if p > 0:
                        nxt = self._move(cell, move)
                        outcomes[nxt] = outcomes.get(nxt, 0.0) + p
                self.P[s][a] = [(p, n, self.TERMINALS.get(self.cells[n], self.living_reward),
                                 self.cells[n] in self.TERMINALS) for n, p in sorted(outcomes.items())]
        self.initial_state_distrib = np.eye(len(self.cells))[self.index[(1, 1)]]
        self._setup(len(self.cells), 4)

    def _move(self, cell: tuple[int, int], move: int) -> int:
        dx, dy = self.MOVES[move]
        nxt = (cell[0] + dx, cell[1] + dy)
        if nxt == self.WALL or not (1 <= nxt[0] <= 4 and 1 <= nxt[1] <= 3):
            nxt = cell
        return self.index[nxt]
