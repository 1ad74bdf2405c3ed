"""seqrl's stochastic envs and the value-iteration oracle, checked against hand-solved values."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from seqrl.diagnostics.oracle import oracle_return, policy_return, value_iteration
from seqrl.envs import make_env
from seqrl.envs.tabular import GambleEnv, GridworldEnv
from seqrl.errors import SeqrlError


@pytest.mark.parametrize("env_id", ["seqrl/Gamble-v0", "seqrl/Gridworld-v0"])
def test_env_checker(env_id):
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env", [GambleEnv(), GridworldEnv(), GambleEnv([[[0.3, 2.0], [0.7, -1.0]], [[1.0, 0.1]]])])
def test_P_matches_step_frequencies(env):
    rng_states = [s for s in env.P if not all(o[3] and o[1] == s for a in env.P[s] for o in env.P[s][a])]
    for s in rng_states[:4]:
        for a in range(env.action_space.n):
            counts: dict = {}
            env.reset(seed=123)
            n = 4000
            for _ in range(n):
                env.s = s
                ns, r, term, _, _ = env.step(a)
                counts[(ns, round(r, 6), term)] = counts.get((ns, round(r, 6), term), 0) + 1
            for p, ns, r, term in env.P[s][a]:
                assert abs(counts.get((ns, round(r, 6), term), 0) / n - p) < 0.03


def test_gamble_oracle_and_policy_values():
    env = GambleEnv()  # gamble: 0.1 * 10 + 0.9 * -5 = -3.5; safe: +1
    assert oracle_return(env, horizon=1) == pytest.approx(1.0)
    assert policy_return(env, np.array([[1.0, 0.0], [1.0, 0.0]]), horizon=1) == pytest.approx(-3.5)
    assert policy_return(env, np.array([[0.5, 0.5], [0.5, 0.5]]), horizon=1) == pytest.approx(-1.25)
    assert oracle_return(GambleEnv([[[0.5, 4.0], [0.5, 0.0]], [[1.0, 1.0]]]), 1) == pytest.approx(2.0)


def test_tiny_chain_by_hand():
    """Two states: from 0, 'go' reaches 1 for +1 w.p. 0.5 (else stays, 0); from 1 'go' ends for +2. H=3."""

    class Chain(GambleEnv):
        def __init__(self):
            super().__init__()
            self.P = {0: {0: [(0.5, 1, 1.0, False), (0.5, 0, 0.0, False)], 1: [(1.0, 0, 0.0, True)]},
                      1: {0: [(1.0, 1, 2.0, True)], 1: [(1.0, 1, 0.0, True)]}}

    # V2(1)=2, V2(0)=.5*(1+0)+.5*0=.5; V1(0)=.5*(1+2)+.5*.5=1.75; V0(0)=.5*(1+2)+.5*1.75=2.375
    V, pi = value_iteration(Chain().P, 2, 2, horizon=3)
    assert V[0, 0] == pytest.approx(2.375) and V[1, 0] == pytest.approx(1.75) and V[2, 0] == pytest.approx(0.5)
    assert pi[0].tolist() == [0, 0]


def test_gridworld_matches_aima_values():
    """AIMA fig. 17.3 (R = -0.04, gamma 1): U(1,1) = 0.705 ... Our rewards are paid per transition (entering a
    terminal pays its value instead of the step cost), so each value here is AIMA's minus one step cost."""
    env = GridworldEnv(living_reward=-0.04)
    V, _ = value_iteration(env.P, len(env.cells), 4, horizon=100)
    aima = {(1, 1): 0.705, (1, 2): 0.762, (1, 3): 0.812, (2, 3): 0.868, (3, 3): 0.918, (2, 1): 0.655,
            (3, 1): 0.611, (4, 1): 0.388, (3, 2): 0.660}
    for cell, u in aima.items():
        assert V[0, env.index[cell]] == pytest.approx(u + 0.04, abs=1.5e-3), cell


def test_gridworld_default_oracle_equals_policy_evaluation_by_linear_solve():
    env = gym.make("seqrl/Gridworld-v0")
    u = env.unwrapped
    assert u.slip == 0.2 and u.living_reward == -0.03
    # AIMA's optimal policy for step costs between -0.085 and -0.022: up the left side, right along the top
    arrows = {(1, 1): 0, (1, 2): 0, (1, 3): 1, (2, 3): 1, (3, 3): 1, (2, 1): 3, (3, 1): 3, (4, 1): 3, (3, 2): 0}
    n = len(u.cells)
    A, b = np.eye(n), np.zeros(n)
    for cell, a in arrows.items():
        s = u.index[cell]
        for p, ns, r, done in u.P[s][a]:
            b[s] += p * r
            if not done:
                A[s, ns] -= p
    V = np.linalg.solve(A, b)
    assert oracle_return(env, env.spec.max_episode_steps) == pytest.approx(V[u.index[(1, 1)]], abs=1e-6)


def test_bad_env_kwargs():
    with pytest.raises(SeqrlError, match="sum to 1"):
        make_env("seqrl/Gamble-v0", {"arms": [[[0.5, 1.0]]]})
    with pytest.raises(SeqrlError, match="slip"):
        make_env("seqrl/Gridworld-v0", {"slip": 2})


def test_stochastic_wrapper_is_seeded_and_replaces_actions():
    env = make_env("seqrl/Stochastic-v0", {"env_id": "seqrl/Gamble-v0", "p": 1.0})
    picks = []
    for seed in range(200):
        env.reset(seed=seed)
        _, r, *_ = env.step(1)  # always asks for the safe arm; p=1 replaces it with a random arm
        picks.append(r == 1.0)
    assert 0.35 < np.mean(picks) < 0.65
    a = make_env("seqrl/Stochastic-v0", {"env_id": "Hopper-v5", "noise_std": 0.3, "push_prob": 0.5, "push_force": 5.0})
    b = make_env("seqrl/Stochastic-v0", {"env_id": "Hopper-v5", "noise_std": 0.3, "push_prob": 0.5, "push_force": 5.0})
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for _ in range(20):
        oa, *_ = a.step(np.zeros(3, np.float32))
        ob, *_ = b.step(np.zeros(3, np.float32))
    np.testing.assert_array_equal(oa, ob)
    c = make_env("Hopper-v5")
    oc, _ = c.reset(seed=3)
    for _ in range(20):
        oc, *_ = c.step(np.zeros(3, np.float32))
    assert not np.allclose(oa, oc)
