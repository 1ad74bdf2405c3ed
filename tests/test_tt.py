"""Trajectory Transformer: tokens, loss weights, masked value keys, and the planner (cached == uncached)."""

import dataclasses

import numpy as np
import pytest
import torch

from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes, WindowSampler
from seqrl.errors import SeqrlError
from seqrl.hub import from_pretrained, save_pretrained
from seqrl.models.tt import KVBuffer, TrajectoryTransformer, TTConfig
from seqrl.policies.tt import TokenWindow, TTPolicy, beam_plan, draw, filter_bins, planner_settings

SMALL = TTConfig(embed_dim=16, n_layer=2, n_head=2, context_len=4, plan_context=2, plan_window=2, num_bins=10,
                 beam_width=6,
                 horizon=3, n_expand=2, termination_penalty=-10.0)
BANDED = dataclasses.replace(SMALL, attention_band=1, plan_window=3, context_len=3)  # a token's reach: 2 transitions


def make_model(data, cfg=SMALL, seed=0):
    flat = FlatEpisodes(data, discount=cfg.discount, termination_penalty=cfg.termination_penalty)
    torch.manual_seed(seed)
    model = TrajectoryTransformer(cfg, DataSpec.from_episodes(data, "synthetic"))
    model.prepare(flat)
    return model.eval(), flat


def test_values_carry_the_termination_penalty(synthetic):
    flat = FlatEpisodes(synthetic, discount=0.9, termination_penalty=-10.0)
    r = synthetic.episodes[0]["rewards"].astype(np.float64)  # episode 0 terminates (5 steps)
    r[-1] -= 10.0
    expected = [sum(0.9 ** (j - t - 1) * r[j] for j in range(t + 1, 5)) for t in range(5)]
    np.testing.assert_allclose(flat.values[:5].numpy(), expected, rtol=1e-5)
    assert FlatEpisodes(synthetic).values is None


def test_tokens_are_transition_major_with_per_column_bins(synthetic):
    model, flat = make_model(synthetic)
    batch = WindowSampler(flat, 4, 8, seed=0).sample()
    tokens = model.tokenize(batch)  # [B, K * D]
    d = model.transition_dim
    assert d == 3 + 2 + 2 and tokens.shape == (8, 4 * d)
    b, k = 5, 3
    joined = np.concatenate([batch.observations[b, k], batch.actions[b, k],
                             [batch.rewards[b, k] - 10.0 * batch.terminations[b, k]], [batch.values[b, k]]])
    assert tokens[b, k * d:(k + 1) * d].tolist() == model.discretizer.encode(joined[None])[0].tolist()
    # one embedding row per (column, bin): the same bin in two columns embeds differently
    t = torch.zeros(1, d, dtype=torch.long)
    x = model.embed_token(t + torch.arange(d) * SMALL.num_bins)
    assert not torch.allclose(x[0, 0], x[0, 1])


def test_loss_weights_scale_the_action_tokens(synthetic):
    batch = WindowSampler(FlatEpisodes(synthetic, discount=0.99, termination_penalty=-10.0), 4, 16, seed=1).sample()
    losses = {}
    for w in (1.0, 5.0):
        model, _ = make_model(synthetic, dataclasses.replace(SMALL, action_weight=w, dropout=0.0, attn_dropout=0.0))
        out = model(batch)
        losses[w] = out.loss.item()
        action_ce = out.metrics["action_ce"].item()
    valid = batch.attention_mask.bool().repeat_interleave(7, 1)
    m = valid[:, 1:] & valid[:, :-1]
    cols = (torch.arange(1, 4 * 7) % 7).expand_as(m)
    n_act = (m & (cols >= 3) & (cols < 5)).sum().item()
    # loss = sum(w * ce * mask) / sum(mask): raising the action weight by 4 adds 4 * (action CE sum) / count
    assert losses[5.0] - losses[1.0] == pytest.approx(4 * action_ce * n_act / m.sum().item(), rel=1e-4)


def test_value_tokens_are_never_attended_to(synthetic):
    model, flat = make_model(synthetic)
    tokens = model.tokenize(WindowSampler(flat, 4, 2, seed=2).sample())[:, :-1]
    d, n = model.transition_dim, tokens.shape[1]
    index = torch.arange(n)
    valid = torch.ones(2, n, dtype=torch.bool)
    positions = index.expand(2, n)
    mask = model.attention_mask(index, index, valid)
    base = model.logits(tokens, 0, positions, mask)
    changed = tokens.clone()
    changed[:, d - 1] = (changed[:, d - 1] + 3) % SMALL.num_bins  # the first value token
    other = model.logits(changed, 0, positions, mask)
    diff = (other - base).abs().amax((0, 2))
    assert diff[d - 1] > 0  # its own position still reads it (residual stream) ...
    assert torch.all(diff[torch.arange(n) != d - 1] == 0)  # ... no other position does


def test_filter_and_draw_by_hand():
    logits = torch.log(torch.tensor([[0.1, 0.2, 0.3, 0.4]]))
    # drop the least likely bins holding < 0.35 of the mass: 0.1 (cum 0.1) and 0.2 (cum 0.3)
    torch.testing.assert_close(filter_bins(logits, cdf=0.35), torch.tensor([[0.0, 0.0, 3 / 7, 4 / 7]]))
    torch.testing.assert_close(filter_bins(logits, k=1), torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
    probs = torch.tensor([[0.1, 0.2, 0.3, 0.4]]).expand(4, 4)
    assert draw(probs, torch.tensor([0.05, 0.15, 0.55, 0.99])).tolist() == [0, 1, 2, 3]


def prefix_of(model, lengths, seed=0):
    """Random real-looking prefixes: `lengths` context transitions per env (left-padded) + an observation."""
    g = torch.Generator().manual_seed(seed)
    d, n_ctx = model.transition_dim, max(lengths)
    prefix = torch.randint(0, model.cfg.num_bins, (len(lengths), n_ctx * d + model.spec.obs_dim), generator=g)
    first = torch.tensor([(n_ctx - k) * d for k in lengths])
    return prefix, first


def test_cached_and_uncached_plans_are_equal(synthetic):
    model, _ = make_model(synthetic)
    # horizon 4 with a 2-transition window: the window slides several times inside one plan
    settings = planner_settings(model, horizon=4, beam_width=5)
    prefix, first = prefix_of(model, [2, 0, 1])
    plans = [beam_plan(model, prefix, first, settings, [np.random.default_rng([7, e]) for e in range(3)],
                       use_cache=c) for c in (True, False)]
    assert plans[0].shape == (3, 4 * model.transition_dim - model.spec.obs_dim)
    assert torch.equal(plans[0], plans[1])


def test_an_envs_plan_does_not_depend_on_the_others(synthetic):
    model, _ = make_model(synthetic)
    settings = planner_settings(model)
    prefix, first = prefix_of(model, [2, 0, 1])  # left padding differs between envs
    rngs = lambda: [np.random.default_rng([3, e]) for e in range(3)]  # noqa: E731
    together = beam_plan(model, prefix, first, settings, rngs())
    for e in range(3):
        n = int(first[e])  # the env alone, without the padding the batch gave it
        alone = beam_plan(model, prefix[e:e + 1, n:], first[e:e + 1] - n, settings, rngs()[e:e + 1])
        assert torch.equal(together[e], alone[0])


@pytest.mark.parametrize("cfg", [SMALL, BANDED], ids=["window", "banded"])
def test_policy_cached_uncached_and_after_save_load(synthetic, tmp_path, cfg):
    model, _ = make_model(synthetic, cfg)
    save_pretrained(model, tmp_path / "tt")
    loaded = from_pretrained(str(tmp_path / "tt"))
    assert torch.equal(loaded.bin_edges, model.bin_edges) and loaded.cfg == model.cfg
    rng = np.random.default_rng(0)
    steps = [(rng.normal(size=(2, 3)).astype(np.float32), rng.normal(size=2)) for _ in range(4)]
    runs = []
    for m, cache in ((model, True), (model, False), (loaded, True)):
        p = TTPolicy(m, 2, use_cache=cache)
        p.reset(np.zeros(2), np.arange(2), np.array([0, 1]))
        runs.append(np.stack([p.act(obs, r, np.arange(2)) for obs, r in steps]))
    assert runs[0].shape == (4, 2, 2)
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
    # the context holds at most plan_context real transitions, each ending in the placeholder value bin
    assert len(p.context[0]) == cfg.plan_context and int(p.context[0][-1][-1]) == SMALL.num_bins - 1


def test_cached_decode_matches_the_transformers_forward(synthetic):
    model, _ = make_model(synthetic)
    d = model.transition_dim
    prefix, first = prefix_of(model, [2, 0, 1], seed=4)  # T0 = 2D + 3, rows left-padded differently
    kv = KVBuffer(model, 3, 64, prefix.device)
    keys = torch.arange(prefix.shape[1])
    starts = first
    mask = model.attention_mask(keys, keys, keys[None] >= starts[:, None])
    cached = model.cached_logits(prefix, 0, (keys[None] - starts[:, None]).clamp(min=0), mask, kv)
    full = model.logits(prefix, 0, (keys[None] - starts[:, None]).clamp(min=0), mask)
    real = keys[None] >= starts[:, None]
    torch.testing.assert_close(cached[real], full[real], atol=1e-5, rtol=1e-5)
    tokens = prefix
    for step in range(d):  # then one token at a time, checked against a fresh full forward
        tokens = torch.cat([tokens, torch.randint(0, SMALL.num_bins, (3, 1))], 1)
        t = tokens.shape[1]
        keys = torch.arange(t)
        valid = keys[None] >= starts[:, None]
        inc = model.cached_logits(tokens[:, -1:], t - 1, keys[None, -1:] - starts[:, None],
                                  model.attention_mask(keys[-1:], keys, valid), kv)[:, -1]
        ref = model.logits(tokens, 0, (keys[None] - starts[:, None]).clamp(min=0),
                           model.attention_mask(keys, keys, valid))[:, -1]
        torch.testing.assert_close(inc, ref, atol=1e-5, rtol=1e-5)


def test_banded_mask_by_hand(synthetic):
    """Band 1 transition (D = 7 tokens): a query sees itself and the 6 tokens before it, never a value token."""
    model, _ = make_model(synthetic, BANDED)
    index = torch.arange(20)
    allowed = model.attention_mask(index, index, torch.ones(1, 20, dtype=torch.bool))[0, 0]
    assert torch.nonzero(allowed[15]).flatten().tolist() == [9, 10, 11, 12, 14, 15]  # 13 is a value token (13 % 7)
    assert torch.nonzero(allowed[13]).flatten().tolist() == [7, 8, 9, 10, 11, 12]  # a value query: not itself
    assert torch.nonzero(allowed[2]).flatten().tolist() == [0, 1, 2]


def test_banded_stream_computes_the_forward_over_the_whole_history(synthetic):
    """prefill() then one token at a time through the sliding cache gives at every position the logits of the
    banded forward over the whole sequence (6 transitions, twice the training window), each row left-padded
    differently; and a banded token's logits do not depend on where its window starts."""
    model, _ = make_model(synthetic, BANDED)
    d = model.transition_dim
    prefix, first = prefix_of(model, [2, 0, 1], seed=5)
    tokens = torch.cat([prefix, torch.randint(0, SMALL.num_bins, (3, 4 * d))], 1)
    index = torch.arange(tokens.shape[1])
    valid = index[None] >= first[:, None]
    full = model.logits(tokens, 0, model.positions(index, first), model.attention_mask(index, index, valid))
    logits, cache = model.prefill(prefix, first)
    torch.testing.assert_close(logits, full[:, prefix.shape[1] - 1], atol=1e-5, rtol=1e-5)
    for p in range(prefix.shape[1], tokens.shape[1]):
        torch.testing.assert_close(model.stream_logits(tokens[:, p], p % d, cache), full[:, p], atol=1e-5,
                                   rtol=1e-5, msg=f"position {p}")
    late = 4 * d  # a window starting 2 transitions later still holds the reach of the position after it
    cropped = model.logits(tokens[:, late:], late, model.positions(index[late:], first.clamp(min=late)),
                           model.attention_mask(index[late:], index[late:], valid[:, late:]))
    torch.testing.assert_close(cropped[:, 2 * d:], full[:, late + 2 * d:], atol=1e-5, rtol=1e-5)


def test_banded_streamed_and_uncached_plans_are_equal(synthetic):
    model, _ = make_model(synthetic, BANDED)
    settings = planner_settings(model, horizon=4, beam_width=5)  # the 3-transition window slides within a plan
    prefix, first = prefix_of(model, [2, 0, 1])
    plans = [beam_plan(model, prefix, first, settings, [np.random.default_rng([7, e]) for e in range(3)],
                       use_cache=c) for c in (True, False)]
    assert torch.equal(plans[0], plans[1])


def test_banded_config_needs_a_window_that_holds_the_reach():
    with pytest.raises(SeqrlError, match="--context-len\\) >= n_layer \\* band \\+ 1 = 3; got 2"):
        dataclasses.replace(BANDED, plan_window=2)
    with pytest.raises(SeqrlError, match="--attention-band -1 needs 0 <= band"):
        dataclasses.replace(BANDED, attention_band=-1)


def test_window_crops_whole_transitions_by_hand(synthetic):
    model, _ = make_model(synthetic)
    d, o = model.transition_dim, model.spec.obs_dim  # 7, 3
    for n_tokens, first, expected in [(5 * d + o, 0, d), (4 * d + o, 0, 0), (5 * d - 1, 0, 0), (5 * d, 0, d),
                                      (6 * d + o, d, 2 * d)]:
        win = TokenWindow(model, torch.zeros(1, n_tokens, dtype=torch.long), torch.tensor([first]), 5 * d - 1)
        assert int(win.window_starts()[0]) == expected, (n_tokens, first)


def test_context_rows_are_the_previous_step(synthetic):
    model, _ = make_model(synthetic)
    p = TTPolicy(model, 1, beam_width=2, horizon=1)
    p.reset(np.zeros(1), np.arange(1), np.arange(1))
    obs0, obs1 = np.array([[0.3, -0.2, 1.0]], np.float32), np.array([[0.1, 0.4, -1.0]], np.float32)
    a0 = p.act(obs0, np.array([99.0]), np.arange(1))  # the first reward is ignored
    p.act(obs1, np.array([0.7]), np.arange(1))
    row = p.context[0][-1]
    expected = model.discretizer.encode(np.concatenate([obs0[0], a0[0], [0.7]]), slice(0, 6))
    assert row[:6].tolist() == expected.tolist() and len(p.context[0]) == 1


class StubTT:
    """A fake TT with obs_dim 1, act_dim 1 (D = 4, 5 bins): action bins 1 and 4 equally likely, the reward is
    the action's bin (centres 0..4), the value after it is (4 - bin) / 10: the best plan's first action is bin 4
    and only if rewards and values sit in their own slots of the score."""

    def __init__(self):
        from seqrl.data.spec import DataSpec
        from seqrl.models.tt import TrajectoryTransformer

        self.spec = DataSpec(obs_shape=[1], act_dim=1, discrete=False, action_low=[-1.0], action_high=[1.0])
        self.transition_dim, self.cfg = 4, TTConfig(num_bins=5, n_layer=1, n_head=1, embed_dim=4)
        self.bin_centres = torch.tensor([[0.0] * 5, [0.0] * 5, [0, 1, 2, 3, 4.0], [0, 0.1, 0.2, 0.3, 0.4]])
        self.band = None
        self.attention_mask = lambda q, k, valid: TrajectoryTransformer.attention_mask(self, q, k, valid)
        self.positions = lambda index, first: TrajectoryTransformer.positions(self, index, first)

    def logits(self, tokens, start, positions, mask):
        cols = (torch.arange(start, start + tokens.shape[1]) + 1) % 4  # the column each position predicts
        out = torch.full((*tokens.shape, 5), -30.0)
        out[:, cols == 1, 1] = out[:, cols == 1, 4] = 0.0  # action: bins 1 and 4
        out[:, cols == 0, 0] = 0.0  # next observation: bin 0
        act = torch.roll(tokens, 1, dims=1)  # the token before a value-predicting position is the reward
        for i in torch.nonzero(cols == 2).flatten():  # reward: the action's bin
            out[torch.arange(len(tokens)), i, tokens[:, i]] = 30.0
        for i in torch.nonzero(cols == 3).flatten():  # value: 4 - the action's bin
            out[torch.arange(len(tokens)), i, 4 - act[:, i]] = 30.0
        return out


def test_beam_scores_rewards_and_values_in_their_slots():
    stub = StubTT()
    settings = TTConfig(beam_width=4, horizon=2, n_expand=4, plan_context=1, plan_window=3, k_obs=1, k_act=0,
                        cdf_act=0.0, discount=0.9, context_len=3)
    prefix, first = torch.zeros(2, 1, dtype=torch.long), torch.zeros(2, dtype=torch.long)
    plan = beam_plan(stub, prefix, first, settings, [np.random.default_rng(e) for e in range(2)], use_cache=False)
    assert plan.shape == (2, 2 * 4 - 1)
    assert plan[:, 0].tolist() == [4, 4] and plan[:, 1].tolist() == [4, 4]  # best action and its reward bin


def test_training_loss_and_gradients_match_the_plain_autograd_implementation(synthetic, monkeypatch):
    """TT's training step (chunked attention with dropout and a hand-written backward, recomputed MLP)
    gives the loss and gradients of the plain autograd expressions it replaced, with the same dropout draws."""
    import seqrl.models.backbone as backbone

    def plain_attention(q, k, v, allowed, p, scale):  # the expression DroppedAttention computes
        scores = (q @ k.transpose(-1, -2)) * scale
        weights = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min).softmax(-1)
        return backbone.dropout(weights, p, True) @ v

    cfg = dataclasses.replace(SMALL, attn_dropout=0.1, dropout=0.1)
    batch = WindowSampler(FlatEpisodes(synthetic, discount=cfg.discount, termination_penalty=cfg.termination_penalty),
                          4, 16, seed=1).sample()
    runs = []
    for fast in (True, False):
        with monkeypatch.context() as patch:
            if not fast:
                patch.setattr(backbone.DroppedAttention, "apply", plain_attention)
            model, _ = make_model(synthetic, dataclasses.replace(cfg, recompute_mlp=fast))
            model.train()
            torch.manual_seed(3)
            loss = model(batch).loss
            loss.backward()
            runs.append((loss.detach(), {n: p.grad for n, p in model.named_parameters() if p.grad is not None}))
    (fast_loss, fast_grads), (plain_loss, plain_grads) = runs
    torch.testing.assert_close(fast_loss, plain_loss, rtol=1e-6, atol=1e-6)
    assert fast_grads.keys() == plain_grads.keys()
    for name, grad in plain_grads.items():
        torch.testing.assert_close(fast_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_action_mse_of_a_perfect_token_predictor_is_the_binning_error(synthetic):
    """action_mse decodes the most likely bin at each action token: with logits that pick the true bin it is
    the squared error of the bins' centres against the data's actions, in [-1, 1] units."""
    model, flat = make_model(synthetic)
    batch = WindowSampler(flat, 4, 16, seed=2).sample()
    target = model.tokenize(batch)[:, 1:]
    model.logits = lambda tokens, start, positions, mask: 10.0 * torch.nn.functional.one_hot(target, SMALL.num_bins)
    obs, act = model.spec.obs_dim, model.spec.act_dim
    actions = batch.actions[batch.attention_mask.bool()]  # [n, act_dim] of the valid steps
    binned = model.discretizer.decode(model.discretizer.encode(actions, slice(obs, obs + act)), slice(obs, obs + act))
    low, high = torch.tensor(model.spec.action_low), torch.tensor(model.spec.action_high)
    unit = [2 * (x.float() - low) / (high - low) - 1 for x in (binned, actions)]
    assert float(((unit[0] - unit[1]) ** 2).mean()) > 0  # the bins do lose something
    assert float(model(batch).metrics["action_mse"]) == pytest.approx(float(((unit[0] - unit[1]) ** 2).mean()),
                                                                      rel=1e-5)
