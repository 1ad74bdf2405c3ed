"""Decision Transformer: shapes, masking, learning, save/load, the rollout's return-to-go decrement."""

import numpy as np
import pytest
import torch

from seqrl.config import TrainConfig
from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes, WindowSampler
from seqrl.errors import SeqrlError
from seqrl.hub import from_pretrained, save_pretrained
from seqrl.models.dt import DecisionTransformer, DTConfig, FoldedEnds
from seqrl.policies.dt import dt_policy
from seqrl.training.trainer import fit
from tests.conftest import TINY_DT, make_episode


def tiny_model(data, cfg=TINY_DT, seed=0):
    torch.manual_seed(seed)
    return DecisionTransformer(cfg, DataSpec.from_episodes(data, "test"))


def test_forward_shapes_and_finite_loss(synthetic):
    model = tiny_model(synthetic)
    batch = WindowSampler(FlatEpisodes(synthetic), 4, 6, seed=0).sample()
    out = model(batch)
    assert out.loss.ndim == 0 and torch.isfinite(out.loss)
    h = model.hidden_states(batch.observations, batch.actions, batch.returns_to_go, batch.timesteps,
                            batch.attention_mask)
    assert h.shape == (6, 4, TINY_DT.embed_dim)


def test_left_padding_does_not_change_the_action(synthetic):
    model = tiny_model(synthetic).eval()
    flat = FlatEpisodes(synthetic)
    b = flat.windows(torch.tensor([7]), 4)  # two padded slots
    full = model.act(b.observations, b.actions, b.returns_to_go, b.timesteps, b.attention_mask)
    short = model.act(b.observations[:, 1:], b.actions[:, 1:], b.returns_to_go[:, 1:], b.timesteps[:, 1:],
                      b.attention_mask[:, 1:])
    torch.testing.assert_close(full, short, atol=1e-5, rtol=0)


def test_action_at_t_ignores_future_action_token(synthetic):
    model = tiny_model(synthetic).eval()
    b = FlatEpisodes(synthetic).windows(torch.tensor([10]), 4)
    a1 = model.act(b.observations, b.actions, b.returns_to_go, b.timesteps, b.attention_mask)
    actions = b.actions.clone()
    actions[:, -1] = 0.9
    a2 = model.act(b.observations, actions, b.returns_to_go, b.timesteps, b.attention_mask)
    torch.testing.assert_close(a1, a2)


def test_loss_goes_down(synthetic):
    model = tiny_model(synthetic)
    sampler = WindowSampler(FlatEpisodes(synthetic), 4, 32, seed=0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    batch = sampler.sample()
    first = float(model(batch).loss)
    for _ in range(60):
        loss = model(batch).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(model(batch).loss) < 0.5 * first


def test_discrete_actions_cross_entropy():
    from seqrl.data.episodes import Episodes

    rng = np.random.default_rng(0)
    data = Episodes([make_episode(6, discrete=4, rng=rng) for _ in range(3)],
                    {"action_space": {"type": "Discrete", "n": 4}})
    model = tiny_model(data)
    assert model.spec.discrete and model.spec.num_actions == 4
    batch = WindowSampler(FlatEpisodes(data), 4, 8, seed=0).sample()
    assert batch.actions.dtype == torch.int64
    loss = model(batch).loss
    assert loss > 0 and torch.isfinite(loss)
    act = model.eval().act(batch.observations, batch.actions, batch.returns_to_go, batch.timesteps,
                           batch.attention_mask)
    assert act.shape == (8,) and act.dtype == torch.int64 and int(act.max()) < 4


def test_save_load_gives_same_actions(synthetic, tmp_path):
    model = tiny_model(synthetic).eval()
    save_pretrained(model, tmp_path / "m")
    loaded = from_pretrained(str(tmp_path / "m"))
    assert loaded.spec == model.spec and loaded.cfg == model.cfg
    b = WindowSampler(FlatEpisodes(synthetic), 4, 5, seed=1).sample()
    args = (b.observations, b.actions, b.returns_to_go, b.timesteps, b.attention_mask)
    torch.testing.assert_close(model.act(*args), loaded.act(*args), atol=0, rtol=0)
    assert not list((tmp_path / "m").glob("*.pkl")) and not list((tmp_path / "m").glob("*.bin"))


def test_actions_stay_in_env_bounds(synthetic):
    import dataclasses

    model = tiny_model(synthetic)
    spec = dataclasses.replace(model.spec, action_low=[-2.0, 0.0], action_high=[2.0, 1.0])
    model = DecisionTransformer(TINY_DT, spec).eval()
    b = FlatEpisodes(synthetic).windows(torch.arange(10), 4)
    a = model.act(b.observations, b.actions * 100, b.returns_to_go, b.timesteps, b.attention_mask)
    assert (a[:, 0] >= -2).all() and (a[:, 0] <= 2).all() and (a[:, 1] >= 0).all() and (a[:, 1] <= 1).all()


def test_policy_decrements_target_by_each_reward(synthetic):
    model = tiny_model(synthetic)
    policy = dt_policy(model, num_envs=2)
    policy.reset(np.array([100.0, 50.0]), np.array([0, 1]))
    obs = np.zeros((2, 3), np.float32)
    rewards = [np.array([0.0, 0.0]), np.array([3.0, -1.0]), np.array([2.5, 4.0]), np.array([1.0, 1.0])]
    for r in rewards:
        policy.act(obs, r, np.array([0, 1]))
    # first reward is ignored (episode start); rtg history = target, target-3, target-5.5, target-6.5
    assert policy.rtg[0, -4:].tolist() == pytest.approx([100.0, 97.0, 94.5, 93.5])
    assert policy.rtg[1, -4:].tolist() == pytest.approx([50.0, 51.0, 47.0, 46.0])
    assert policy.timesteps[0, -4:].tolist() == [0, 1, 2, 3]
    assert policy.mask[0].tolist() == [1, 1, 1, 1]
    # resetting one slot leaves the other alone
    policy.reset(np.array([7.0]), np.array([1]))
    policy.act(obs[:1], np.array([9.0]), np.array([1]))
    assert policy.rtg[1, -1] == pytest.approx(7.0) and policy.mask[1].tolist() == [0, 0, 0, 1]
    assert policy.rtg[0, -1] == pytest.approx(93.5)


def test_policy_matches_model_on_the_same_window(synthetic):
    """The batched rollout state feeds the model exactly the window the sampler would build."""
    model = tiny_model(synthetic).eval()
    ep = synthetic.episodes[3]
    policy = dt_policy(model, 1)
    total = float(ep["rewards"].sum())
    policy.reset(np.array([total]), np.array([0]))
    prev_r = 0.0
    for t in range(6):
        a = policy.act(ep["observations"][t:t + 1], np.array([prev_r]), np.array([0]))
        prev_r = float(ep["rewards"][t])
    flat = FlatEpisodes(synthetic)
    start = int(flat.starts[3])
    b = flat.windows(torch.tensor([start + 5]), 4)
    actions = b.actions.clone()
    actions[:, :-1] = policy.actions[0, :-1]  # the policy's own earlier actions
    ref = model.act(b.observations, actions, b.returns_to_go, b.timesteps, b.attention_mask)
    np.testing.assert_allclose(a, ref.numpy(), atol=1e-5)


@pytest.mark.parametrize("bounds", [([-2.0, 0.0], [0.5, 3.0]), ([-np.inf] * 2, [np.inf] * 2)])
def test_folded_stream_ends_equal_step_tokens_and_env_action(bounds):
    """The stream's folded embedding of a_{t-1}, R_t, s_t matches step_tokens, at the first step (t = 0: the
    a-token takes time 0) and past the timestep table's end (clamped), and its action output env_action,
    with bounded and unbounded actions."""
    spec = DataSpec(obs_shape=[3], act_dim=2, discrete=False, action_low=bounds[0], action_high=bounds[1],
                    state_mean=[0.5, -1.0, 2.0], state_std=[2.0, 0.5, 1.5], max_ep_len=9, env_id="test")
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(embed_dim=16, n_layer=1, n_head=2, context_len=4, return_scale=50.0), spec)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.5)
    g = torch.Generator().manual_seed(1)
    t = torch.tensor([0, 1, 4, 8, 9, 15])
    low, high = (torch.tensor(b).clamp(-3, 3) for b in bounds)
    prev = low + (high - low) * torch.rand(6, 2, generator=g)
    obs, rtg = torch.randn(6, 3, generator=g) * 3, torch.randn(6, generator=g) * 100
    hidden = torch.randn(6, 16, generator=g)
    with torch.no_grad():
        ref, ref_actions = model.step_tokens(prev, obs, rtg, t), model.env_action(hidden)
    folded = FoldedEnds(model)
    torch.testing.assert_close(folded.tokens(prev, obs, rtg, t), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(folded.actions(hidden), ref_actions, atol=1e-5, rtol=1e-5)
    assert ref_actions.std() > 0.1  # the actions are not all at the bounds: the check has power


BANDED = DTConfig(embed_dim=16, n_layer=2, n_head=2, dropout=0.1, context_len=6, attention_band=3)


def banded_model(data):
    """A banded DT with weights large enough that attention is sharp (small init makes every window agree)."""
    model = tiny_model(data, BANDED).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.3)
    return model


def test_attention_band_needs_context_for_its_reach():
    with pytest.raises(SeqrlError, match="attention-band"):
        DTConfig(n_layer=3, context_len=20, attention_band=10)
    with pytest.raises(SeqrlError, match="attention-band -1"):
        DTConfig(attention_band=-1)
    assert DTConfig(n_layer=3, context_len=30, attention_band=10).attention_band == 10


def test_banded_action_ignores_steps_beyond_its_reach(synthetic):
    """Band N (3N-1 tokens) and L layers reach L*(3N-2) tokens back from s_t: N=3, L=2 reach 14 tokens,
    down to a_{t-5}; a_{t-6} and everything before it cannot change a_t."""
    model = banded_model(synthetic)
    b = FlatEpisodes(synthetic).windows(torch.tensor([int(FlatEpisodes(synthetic).starts[3]) + 9]), 10)
    base = model.act(b.observations, b.actions, b.returns_to_go, b.timesteps, b.attention_mask)
    for step, changes in ((3, False), (4, True)):  # t = 9: a_3 is outside, a_4 inside
        actions = b.actions.clone()
        actions[:, step] = -actions[:, step]
        moved = model.act(b.observations, actions, b.returns_to_go, b.timesteps, b.attention_mask)
        assert (moved - base).abs().max().item() > 1e-4 if changes else torch.equal(moved, base)


@pytest.mark.parametrize("weights", ["sharp", "trained"])
def test_banded_policy_streams_exactly_what_the_training_window_computes(synthetic, tmp_path, weights):
    """The key/value stream gives, at every step, model.act on the context_len-step window ending there
    (left-padded at the episode start) - also for slots stepped in subsets, in any order (the policy
    reorders its cache rows), and reset mid-way while reordered. On sharp random weights and on a model
    trained by fit()."""
    if weights == "sharp":
        model = banded_model(synthetic)
    else:
        torch.manual_seed(0)
        out = fit(TrainConfig(dataset="synthetic", out=str(tmp_path / "run"), steps=40, batch_size=8, warmup_steps=1,
                              lr=3e-3, checkpoint_every=40, log_every=40), BANDED, synthetic)
        model = from_pretrained(str(out))
    rng = np.random.default_rng(0)
    steps = 20
    obs = rng.normal(size=(steps, 3, 3)).astype(np.float32)
    rewards = rng.normal(size=(steps, 3))
    policy = dt_policy(model, 3)
    policy.reset(np.array([10.0, 20.0, 30.0]), np.arange(3))
    history = {slot: [] for slot in range(3)}  # (obs, rtg, t, action) per step of the current episode
    target = np.array([10.0, 20.0, 30.0])
    worst, short = 0.0, 0.0
    for t in range(steps):
        slots = np.array([0, 1, 2]) if t % 4 or t < 4 else np.array([0, 2])  # slot 1 skips some steps
        if t % 7 == 3:
            slots = np.array([2, 1])  # slot 0 skips some, and the slots come out of order
        if t == 16:
            slots = np.array([1, 2, 0])  # every slot, out of order
        if t == 13:  # slot 2 starts a new episode, its cache row moved by the subset call before
            assert policy.row_slot.tolist() == [0, 2, 1]
            policy.reset(np.array([5.0]), np.array([2]))
            history[2], target[2] = [], 5.0
        last = np.array([rewards[t - 1, s] if history[s] else 0.0 for s in slots])
        actions = policy.act(obs[t, slots], last, slots)
        for j, s in enumerate(slots):
            if history[s]:
                target[s] -= last[j]
            history[s].append((obs[t, s], target[s], len(history[s]), actions[j]))
            steps_s = history[s][-BANDED.context_len:]
            k, pad = len(steps_s), BANDED.context_len - len(steps_s)
            o = torch.zeros(1, BANDED.context_len, 3)
            a = torch.zeros(1, BANDED.context_len, 2)
            r = torch.zeros(1, BANDED.context_len)
            ts = torch.zeros(1, BANDED.context_len, dtype=torch.int64)
            o[0, pad:] = torch.tensor(np.stack([x[0] for x in steps_s]))
            a[0, pad:-1] = torch.tensor(np.stack([x[3] for x in steps_s]))[:-1]
            r[0, pad:] = torch.tensor([x[1] for x in steps_s], dtype=torch.float32)
            ts[0, pad:] = torch.tensor([x[2] for x in steps_s])
            mask = (torch.arange(BANDED.context_len) >= pad).long()[None]
            ref = model.act(o, a, r, ts, mask)
            worst = max(worst, (ref[0] - torch.from_numpy(actions[j])).abs().max().item())
            if k == BANDED.context_len:  # a window of only the band (3 steps) is a different computation
                cut = model.act(o[:, -3:], a[:, -3:], r[:, -3:], ts[:, -3:], mask[:, -3:])
                short = max(short, (cut[0] - torch.from_numpy(actions[j])).abs().max().item())
    assert worst < 1e-5
    if weights == "sharp":  # the check can tell a wrong reach apart
        assert short > 1e-3


def test_banded_policy_streams_discrete_actions_as_the_window_does():
    """A discrete-action banded DT: the stream embeds the previous action's int like the window does."""
    from seqrl.data.episodes import Episodes

    rng = np.random.default_rng(1)
    data = Episodes([make_episode(12, discrete=4, rng=rng) for _ in range(3)],
                    {"action_space": {"type": "Discrete", "n": 4}})
    model = banded_model(data)
    with torch.no_grad():  # no random biases or LayerNorm gains drowning the inputs: the greedy action moves
        for name, p in model.named_parameters():
            if name.endswith("bias") or "ln" in name:
                p.fill_(1.0 if "ln" in name and name.endswith("weight") else 0.0)
    k, steps = BANDED.context_len, 14
    obs = rng.normal(scale=5.0, size=(steps, 2, 3)).astype(np.float32)
    policy = dt_policy(model, 2)
    policy.reset(np.array([10.0, 20.0]), np.arange(2))
    taken = []
    for t in range(steps):
        taken.append(policy.act(obs[t], np.full(2, 0.5), np.arange(2)))
    taken = np.stack(taken, 1)  # [2, steps]
    for t in range(steps):
        lo, pad = max(0, t - k + 1), max(0, k - 1 - t)
        o = torch.zeros(2, k, 3)
        a = torch.zeros(2, k, dtype=torch.int64)
        o[:, pad:] = torch.from_numpy(obs[lo:t + 1].transpose(1, 0, 2))
        a[:, pad:-1] = torch.from_numpy(taken[:, lo:t])
        r = torch.zeros(2, k)
        r[:, pad:] = torch.tensor([[10.0], [20.0]]) - 0.5 * torch.arange(lo, t + 1)
        ts = torch.zeros(2, k, dtype=torch.int64)
        ts[:, pad:] = torch.arange(lo, t + 1)
        mask = (torch.arange(k) >= pad).long().expand(2, k)
        assert model.act(o, a, r, ts, mask).tolist() == taken[:, t].tolist()
    assert len(np.unique(taken)) > 1  # the actions depend on the inputs: the check has power
