import numpy as np

from seqrl.data.targets import decrement_target, flat_discounted_values, flat_returns_to_go, returns_to_go


def test_returns_to_go_hand_computed():
    np.testing.assert_allclose(returns_to_go(np.array([1.0, 2.0, 3.0])), [6.0, 5.0, 3.0])
    np.testing.assert_allclose(returns_to_go(np.array([-1.0, 0.5])), [-0.5, 0.5])


def test_flat_returns_to_go_restart_at_episode_ends():
    rewards = np.array([1.0, 2.0, 3.0, 10.0, 20.0, -1.0])
    ends = np.array([3, 5, 6])
    np.testing.assert_allclose(flat_returns_to_go(rewards, ends), [6, 5, 3, 30, 20, -1])


def test_flat_matches_per_episode_on_random_data():
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 30, size=20)
    rewards = [rng.normal(size=n) for n in lengths]
    flat = flat_returns_to_go(np.concatenate(rewards), np.cumsum(lengths))
    np.testing.assert_allclose(flat, np.concatenate([returns_to_go(r) for r in rewards]), atol=1e-9)


def test_discounted_values_from_the_next_step_by_hand():
    # two episodes: [1, 2, 3] and [4, 5]; V_t = r_{t+1} + g r_{t+2} + ..., 0 at an episode's last step
    v = flat_discounted_values(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array([3, 5]), 0.5)
    np.testing.assert_allclose(v, [2 + 0.5 * 3, 3, 0, 5, 0])


def test_decrement_target():
    np.testing.assert_allclose(decrement_target(np.array([10.0, 5.0]), np.array([3.0, -1.0])), [7.0, 6.0])
