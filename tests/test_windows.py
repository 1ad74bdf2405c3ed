import torch

from seqrl.data.targets import returns_to_go
from seqrl.data.windows import FlatEpisodes, WindowSampler


def test_window_left_pads_at_episode_start(synthetic):
    flat = FlatEpisodes(synthetic)
    # flat index 5 is step 0 of episode 1; index 7 is its step 2
    b = flat.windows(torch.tensor([5, 7, 4]), context_len=4)
    assert b.observations.shape == (3, 4, 3) and b.actions.shape == (3, 4, 2)
    assert b.attention_mask.tolist() == [[0, 0, 0, 1], [0, 1, 1, 1], [1, 1, 1, 1]]
    assert b.timesteps.tolist() == [[0, 0, 0, 0], [0, 0, 1, 2], [1, 2, 3, 4]]
    ep1 = synthetic.episodes[1]
    torch.testing.assert_close(b.observations[1, 1:], torch.from_numpy(ep1["observations"][:3]))
    torch.testing.assert_close(b.returns_to_go[1, 1:], torch.from_numpy(returns_to_go(ep1["rewards"])[:3]).float())
    assert (b.observations[0, :3] == 0).all() and (b.returns_to_go[1, 0] == 0)
    ep0 = synthetic.episodes[0]  # index 4 is the last step of episode 0 (terminated)
    assert b.terminations[2].tolist() == [False, False, False, True]
    torch.testing.assert_close(b.rewards[2], torch.from_numpy(ep0["rewards"][1:5]))


def test_sampler_is_deterministic_and_resumable(synthetic):
    flat = FlatEpisodes(synthetic)
    a = WindowSampler(flat, 4, 8, seed=3)
    b = WindowSampler(flat, 4, 8, seed=3)
    a.sample()
    b.sample()
    state = a.state_dict()
    x = a.sample()
    b.load_state_dict(state)
    y = b.sample()
    assert torch.equal(x.observations, y.observations) and torch.equal(x.timesteps, y.timesteps)


def test_sampler_is_length_weighted(synthetic):
    flat = FlatEpisodes(synthetic)
    s = WindowSampler(flat, 2, 20000, seed=0)
    b = s.sample()
    last_t = b.timesteps[:, -1]
    # each transition equally likely as a window end: episode share ~ length share
    lengths = synthetic.lengths
    first_ep_share = float((b.observations[:, -1, 0].unsqueeze(1) == flat.observations[:5, 0]).any(1).float().mean())
    assert abs(first_ep_share - lengths[0] / lengths.sum()) < 0.02
    assert last_t.max() == lengths.max() - 1


def test_start_anchored_windows_begin_at_the_drawn_step(synthetic):
    flat = FlatEpisodes(synthetic)
    s = WindowSampler(flat, 4, 512, seed=0, anchor="start")
    b = s.sample()
    valid = b.attention_mask.bool()
    assert valid[:, -1].all()  # right-aligned: the last slot is real, padding only on the left
    first_t = torch.where(valid, b.timesteps, 10**6).amin(1)
    n_valid = valid.sum(1)
    # an episode of length L drawn at step t gives min(K, L - t) real steps starting at t
    for i in range(64):
        t, n = int(first_t[i]), int(n_valid[i])
        row_obs = b.observations[i, -n]
        j = int((flat.observations == row_obs).all(1).nonzero()[0])
        length = int(flat.episode_end[j] - flat.episode_start[j])
        assert int(flat.timesteps[j]) == t and n == min(4, length - t)
    assert (first_t[n_valid < 4] > 0).any()  # some windows are cut at an episode's end, not its start
