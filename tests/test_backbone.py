"""seqrl's GPT-2 forward against transformers' GPT2Model, and its dropout."""

import pytest
import torch

from seqrl.models.backbone import causal_mask, dropout, gpt2_backbone, gpt2_forward


def _model(dropout_p: float = 0.0, seed: int = 0):
    torch.manual_seed(seed)
    gpt = gpt2_backbone(16, n_layer=3, n_head=2, dropout=dropout_p, activation="relu", n_positions=12)
    for p in gpt.parameters():  # GPT-2's init leaves LayerNorms at 1/0 and biases at 0: make every weight count
        p.data.normal_(0, 0.3)
    return gpt


def _hf(gpt, x, positions, mask4d):
    return gpt(inputs_embeds=x, attention_mask=mask4d, position_ids=positions).last_hidden_state


@pytest.mark.parametrize("padding", ["right", "left"])
def test_forward_equals_transformers_gpt2(padding):
    gpt = _model().eval()
    b, n = 3, 12
    x = torch.randn(b, n, 16)
    valid = torch.ones(b, n, dtype=torch.int64)
    if padding == "right":
        valid[1, 9:] = 0
        valid[2, 4:] = 0
    else:
        valid[1, :3] = 0
        valid[2, :8] = 0
    positions = torch.arange(n).expand(b, n)
    allowed = causal_mask(valid)
    with torch.no_grad():
        ref = _hf(gpt, x, positions, allowed)
        ours = gpt2_forward(gpt, x + gpt.wpe(positions), allowed)
        sub = gpt2_forward(gpt, x + gpt.wpe(positions), allowed, queries=torch.tensor([1, 4, 7, 10]))
    keep = valid.bool()
    assert torch.allclose(ours[keep], ref[keep], atol=1e-5)
    assert torch.isfinite(ours).all()
    assert torch.allclose(sub, ours[:, [1, 4, 7, 10]], atol=1e-6)  # the last block's query subset


def test_forward_takes_a_head_own_mask():
    gpt = _model(seed=1).eval()
    n = 10
    allowed = torch.ones(n, n, dtype=torch.bool).tril()
    allowed[:, 4] = False  # a key nobody sees (TT's value tokens)
    allowed |= torch.eye(n, dtype=torch.bool)
    allowed = allowed.expand(2, 1, n, n)
    x = torch.randn(2, n, 16)
    positions = torch.arange(n).expand(2, n)
    with torch.no_grad():
        assert torch.allclose(gpt2_forward(gpt, x + gpt.wpe(positions), allowed), _hf(gpt, x, positions, allowed),
                              atol=1e-5)


def test_causal_mask_by_hand():
    m = causal_mask(torch.tensor([[0, 1, 1]]))[0, 0]
    expected = torch.tensor([[True, False, False],  # a padded query with no valid key sees itself
                             [False, True, False],
                             [False, True, True]])
    assert torch.equal(m, expected)
    banded = causal_mask(torch.ones(1, 4), band=2)[0, 0]
    assert torch.equal(banded, torch.tensor([[True, False, False, False],
                                             [True, True, False, False],
                                             [False, True, True, False],
                                             [False, False, True, True]]))


def test_dropout_rate_scale_and_gradient():
    torch.manual_seed(0)
    x = torch.ones(1_000_000, requires_grad=True)
    y = dropout(x, 0.1, training=True)
    kept = y.detach() > 0
    p_eff = round(0.1 * 65536) / 65536
    assert abs(1 - kept.float().mean().item() - 0.1) < 0.002  # binomial sd 3e-4
    assert torch.allclose(y.detach()[kept], torch.full((int(kept.sum()),), 1 / (1 - p_eff)))
    g = torch.randn_like(x)
    y.backward(g)
    assert torch.allclose(x.grad, g * y.detach())  # d(x * mask * scale)/dx = mask * scale, and x = 1
    z = torch.randn(5, 7)
    assert dropout(z, 0.1, training=False) is z and dropout(z, 0.0, training=True) is z
    torch.manual_seed(3)
    a = dropout(z, 0.5, True)
    torch.manual_seed(3)
    assert torch.equal(a, dropout(z, 0.5, True))  # the global generator: seeded runs repeat


def test_training_forward_drops_and_repeats():
    gpt = _model(dropout_p=0.2).train()
    x = torch.randn(2, 12, 16)
    allowed = causal_mask(torch.ones(2, 12))
    torch.manual_seed(5)
    a = gpt2_forward(gpt, x, allowed)
    torch.manual_seed(5)
    b = gpt2_forward(gpt, x, allowed)
    with torch.no_grad():
        clean = gpt2_forward(gpt.eval(), x, allowed)
    assert torch.equal(a, b)
    assert not torch.allclose(a, clean, atol=1e-3)
    a.sum().backward()
    assert all(p.grad is not None for n, p in gpt.named_parameters() if p.requires_grad and "wpe" not in n)


@pytest.mark.parametrize("batch", [1, 7])
def test_dropped_attention_equals_the_plain_expression(batch, monkeypatch):
    """The values and gradients of softmax(mask(q k^T s)) with `dropout` @ v, also split in chunks: the same
    dropout draws, and the arithmetic up to rounding (the scale and 1/(1-p) are applied to smaller tensors)."""
    import seqrl.models.backbone as backbone
    from seqrl.models.backbone import DroppedAttention

    monkeypatch.setattr(backbone, "ATTENTION_CHUNK_BYTES", 3 * 2 * 9 * 24 * 8)  # 3 rows per chunk
    torch.manual_seed(0)
    q = torch.randn(batch, 2, 9, 8, dtype=torch.float64, requires_grad=True)  # 9 of the 24 positions ask
    k, v = (torch.randn(batch, 2, 24, 8, dtype=torch.float64, requires_grad=True) for _ in range(2))
    allowed = causal_mask((torch.rand(batch, 24) > 0.2).long())[:, :, 15:]
    grad = torch.randn(batch, 2, 9, 8, dtype=torch.float64)
    torch.manual_seed(3)
    scores = (q @ k.transpose(-1, -2)) * 0.35
    weights = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min).softmax(-1)
    plain = dropout(weights, 0.1, True) @ v
    plain.backward(grad)
    want = [x.grad.clone() for x in (q, k, v)]
    for x in (q, k, v):
        x.grad = None
    torch.manual_seed(3)
    ours = DroppedAttention.apply(q, k, v, allowed, 0.1, 0.35)
    ours.backward(grad)
    torch.testing.assert_close(ours, plain, rtol=1e-12, atol=1e-12)
    for w, x in zip(want, (q, k, v)):
        torch.testing.assert_close(x.grad, w, rtol=1e-12, atol=1e-12)
    after_ours = torch.get_rng_state()
    torch.manual_seed(3)
    dropout(weights, 0.1, True)
    assert torch.equal(after_ours, torch.get_rng_state())  # the same random draws, so resumed runs repeat
    assert not torch.allclose(ours, weights @ v)  # dropout was applied


def test_dropped_attention_keeps_bf16_inputs_under_autocast():
    """Under CPU autocast the attention runs in its inputs' dtype, forward and backward, close to fp32."""
    from seqrl.models.backbone import DroppedAttention

    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 2, 16, 8) for _ in range(3))
    allowed = causal_mask(torch.ones(2, 16, dtype=torch.long))
    low = [x.bfloat16().requires_grad_() for x in (q, k, v)]
    torch.manual_seed(1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = DroppedAttention.apply(*low, allowed, 0.1, 0.35)
    out.float().sum().backward()
    full = [x.clone().requires_grad_() for x in (q, k, v)]
    torch.manual_seed(1)
    ref = DroppedAttention.apply(*full, allowed, 0.1, 0.35)
    ref.sum().backward()
    assert out.dtype == torch.bfloat16 and all(x.grad.dtype == torch.bfloat16 for x in low)
    torch.testing.assert_close(out.float(), ref, rtol=0.05, atol=0.05)
    for a, b in zip(low, full):
        torch.testing.assert_close(a.grad.float(), b.grad, rtol=0.05, atol=0.1)


@pytest.mark.parametrize("bf16", [False, True])
def test_recomputed_mlp_equals_the_plain_forward_and_backward(bf16, monkeypatch):
    """gpt2_forward(recompute_mlp=True) in training: the same outputs and dropout draws as without, and the
    same gradients up to the order in which the chunks' weight gradients are summed (3 chunks here)."""
    import seqrl.models.backbone as backbone

    monkeypatch.setattr(backbone, "MLP_CHUNK_ROWS", 10)  # 2 x 12 tokens -> chunks of 10, 10, 4
    x = torch.randn(2, 12, 16)
    allowed = causal_mask(torch.ones(2, 12, dtype=torch.long))
    results = []
    for recompute in (False, True):
        gpt = _model(dropout_p=0.1).train()
        torch.manual_seed(7)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = gpt2_forward(gpt, x, allowed, recompute_mlp=recompute)
        out.float().square().sum().backward()
        results.append((out, {n: p.grad for n, p in gpt.named_parameters() if p.grad is not None},
                        torch.get_rng_state()))
    (plain, plain_grads, plain_rng), (ours, our_grads, our_rng) = results
    assert torch.equal(ours, plain) and torch.equal(our_rng, plain_rng)
    assert plain_grads.keys() == our_grads.keys() and any("c_fc" in n for n in our_grads)
    tol = {"rtol": 2e-2, "atol": 2e-2} if bf16 else {"rtol": 1e-5, "atol": 1e-5}
    for name, grad in plain_grads.items():
        torch.testing.assert_close(our_grads[name], grad, **tol, msg=name)
