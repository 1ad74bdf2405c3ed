"""Exact values of discrete MDPs in gymnasium's toy-text layout, P[s][a] = [(prob, next_s, reward, terminated)].

Finite-horizon, undiscounted: the horizon is the env's time limit (`max_episode_steps`), as the
episode a policy is scored on is cut there.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from seqrl.errors import SeqrlError


def tables(env: Any) -> tuple[dict, np.ndarray, int, int]:
    """(P, initial distribution, states, actions) of an env exposing them (unwrapped)."""
    u = getattr(env, "unwrapped", env)
    if not hasattr(u, "P"):
        raise SeqrlError(f"{type(u).__name__} has no transition table P: no oracle for it")
    P = u.P
    n_s = len(P)
    n_a = len(P[0])
    mu = np.asarray(getattr(u, "initial_state_distrib", np.eye(n_s)[0]), dtype=np.float64)
    return P, mu, n_s, n_a


def value_iteration(P: dict, n_s: int, n_a: int, horizon: int, maximize: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Optimal values V[t, s] (t = 0..horizon, V[horizon] = 0) and greedy actions pi[t, s]
    (maximize=False: the worst policy's, the low end of what any policy can achieve)."""
    V = np.zeros((horizon + 1, n_s))
    pi = np.zeros((horizon, n_s), dtype=np.int64)
    for t in range(horizon - 1, -1, -1):
        Q = np.zeros((n_s, n_a))
        for s in range(n_s):
            for a in range(n_a):
                Q[s, a] = sum(p * (r + (0.0 if done else V[t + 1, ns])) for p, ns, r, done in P[s][a])
        V[t] = Q.max(1) if maximize else Q.min(1)
        pi[t] = Q.argmax(1) if maximize else Q.argmin(1)
    return V, pi


def oracle_return(env: Any, horizon: int, maximize: bool = True) -> float:
    """The optimal (maximize=False: the worst) expected return from the start distribution within `horizon` steps."""
    P, mu, n_s, n_a = tables(env)
    V, _ = value_iteration(P, n_s, n_a, horizon, maximize)
    return float(mu @ V[0])


def policy_return(env: Any, policy: np.ndarray, horizon: int) -> float:
    """Exact expected return of a Markov policy: policy[s, a] = probability (or policy[t, s, a])."""
    P, mu, n_s, n_a = tables(env)
    pol = np.asarray(policy, dtype=np.float64)
    if pol.ndim == 2:
        pol = np.broadcast_to(pol, (horizon, n_s, n_a))
    V = np.zeros(n_s)
    for t in range(horizon - 1, -1, -1):
        Q = np.array([[sum(p * (r + (0.0 if done else V[ns])) for p, ns, r, done in P[s][a]) for a in range(n_a)]
                      for s in range(n_s)])
        V = (pol[t] * Q).sum(1)
    return float(mu @ V)
