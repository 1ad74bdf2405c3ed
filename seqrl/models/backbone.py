"""The transformers GPT-2 stack over already-embedded tokens (no word or absolute position embeddings in use)."""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import GPT2Config, GPT2Model
from transformers.utils import logging as hf_logging


def gpt2_backbone(embed_dim: int, n_layer: int, n_head: int, dropout: float, activation: str,
                  n_positions: int, attn_dropout: Optional[float] = None) -> GPT2Model:
    """GPT-2 blocks as the DT paper and Hugging Face use them (inner size 4x embed).

    DT carries token order in the causal mask and its own timestep embedding: every token takes
    position 0, so GPT-2's learned position table reduces to one learned bias vector; TT uses real
    positions. attn_dropout defaults to dropout. The heads run it through gpt2_forward() below.
    """
    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # vocab_size=1 makes GPT2Config warn about its default bos/eos ids
    try:
        cfg = GPT2Config(vocab_size=1, n_positions=n_positions, n_embd=embed_dim, n_layer=n_layer, n_head=n_head,
                         n_inner=4 * embed_dim, activation_function=activation, resid_pdrop=dropout,
                         embd_pdrop=dropout, attn_pdrop=dropout if attn_dropout is None else attn_dropout,
                         bos_token_id=None, eos_token_id=None, use_cache=False, attn_implementation="sdpa")
        gpt = GPT2Model(cfg)
        gpt.wte.weight.requires_grad_(False)  # tokens arrive embedded; an unused trainable table breaks DDP
        return gpt
    finally:
        hf_logging.set_verbosity(verbosity)


DROPOUT_LANES = 65536  # each element's keep/drop is decided by 16 random bits


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout at rate round(p * 2**16) / 2**16 (within 8e-6 of p), from 16 random bits per element.

    Draws 64-bit random words and slices each into four 16-bit lanes, instead of one Bernoulli variate per
    element as torch's CPU dropout does. Uses (and advances) the global torch generator, so seeded runs and
    resumed runs repeat exactly.
    """
    if not training or p == 0:
        return x
    return x * dropout_keep(x.shape, p, x.device).to(x.dtype).mul_(dropout_scale(p))


def dropout_keep(shape: torch.Size, p: float, device: torch.device) -> torch.Tensor:
    """The bool keep mask of `dropout` for a tensor of `shape`: the random draws `dropout` makes."""
    numel = int(np.prod(shape))
    words = torch.empty((numel + 3) // 4, dtype=torch.int64, device=device).random_(-2**63, 2**63 - 1)
    lanes = words.view(torch.int16)[:numel].view(shape)  # uniform on [-2**15, 2**15)
    return lanes >= round(p * DROPOUT_LANES) - DROPOUT_LANES // 2


def dropout_scale(p: float) -> float:
    """What `dropout` multiplies a kept element by: 1 / (1 - its quantized rate)."""
    return DROPOUT_LANES / (DROPOUT_LANES - round(p * DROPOUT_LANES))


ATTENTION_CHUNK_BYTES = 4 << 20  # DroppedAttention works on this many bytes of [heads, Lq, Lk] scores at a time
QUERY_BLOCKS = 4  # DroppedAttention splits the queries into this many blocks, each over the keys it may reach


class DroppedAttention(torch.autograd.Function):
    """softmax(mask(q k^T * scale)) with dropout (`dropout`'s bits and rate), @ v, with a hand-written backward
    that keeps no [B, heads, Lq, Lk] float tensor between the passes.

    Both passes run a few batch rows at a time (ATTENTION_CHUNK_BYTES of scores, which stay in cache) and,
    within them, QUERY_BLOCKS blocks of queries, each against the leading keys that some query of the block
    may attend to: under a causal mask, 5/8 of the full products. The mask is added to the scores as 0 / the
    dtype's minimum and dropout multiplies by the byte keep mask (CPU's masked_fill with a bool mask is
    several times slower than either). The backward recomputes each block's softmax and applies its gradient
    directly; between the passes only the keep mask (one byte per weight) is kept. The arithmetic differs
    from the plain expression in rounding only: the scale multiplies q before the product, 1 / (1 - p)
    multiplies the output instead of the weights, and keys no query may see are left out instead of
    weighted by exactly 0 (tests compare the two). Runs in the inputs' dtype, also under autocast.
    q: [B, heads, Lq, hd]; k, v: [B, heads, Lk, hd]; allowed: [B, 1, Lq, Lk] bool.  -> [B, heads, Lq, hd]
    """

    @staticmethod
    def forward(ctx, q, k, v, allowed, p, scale):
        b, heads, lq, hd = q.shape
        keep = dropout_keep(torch.Size((b, heads, lq, k.shape[2])), p, q.device).view(torch.uint8).flatten(0, 1)
        qs, k3, v3 = (q * scale).flatten(0, 1), k.flatten(0, 1), v.flatten(0, 1)  # [B * heads, L, hd]
        out = torch.empty_like(qs)
        chunks, blocks = DroppedAttention.chunks(q, k), DroppedAttention.blocks(allowed)
        with torch.autocast(q.device.type, enabled=False):
            for rows, hr in chunks:
                for qb, kn in blocks:
                    weights = DroppedAttention.weights(qs[hr, qb], k3[hr, :kn], allowed[rows, :, qb, :kn])
                    out[hr, qb] = torch.bmm(weights.mul_(keep[hr, qb, :kn]), v3[hr, :kn])
        ctx.save_for_backward(qs, k3, v3, allowed, keep)
        ctx.scale, ctx.inv, ctx.chunks, ctx.blocks = scale, dropout_scale(p), chunks, blocks
        return out.mul_(ctx.inv).view(b, heads, lq, hd)

    @staticmethod
    def backward(ctx, grad):
        qs, k, v, allowed, keep = ctx.saved_tensors
        grad = (grad * ctx.inv).flatten(0, 1)  # the gradient at (dropped weights) @ v
        dq, dk, dv = torch.empty_like(qs), torch.zeros_like(k), torch.zeros_like(v)
        with torch.autocast(qs.device.type, enabled=False):
            for rows, hr in ctx.chunks:
                for qb, kn in ctx.blocks:
                    weights = DroppedAttention.weights(qs[hr, qb], k[hr, :kn], allowed[rows, :, qb, :kn])
                    kept = keep[hr, qb, :kn]
                    g = grad[hr, qb]
                    # products with a transposed [Lq, Lk] operand are taken transposed (bmm would copy it)
                    dv[hr, :kn] += torch.bmm(g.transpose(1, 2), weights * kept).transpose(1, 2)
                    d_weights = torch.bmm(g, v[hr, :kn].transpose(1, 2)).mul_(kept)
                    d_scores = torch._softmax_backward_data(d_weights, weights, -1, weights.dtype)
                    dq[hr, qb] = torch.bmm(d_scores, k[hr, :kn])
                    dk[hr, :kn] += torch.bmm(qs[hr, qb].transpose(1, 2), d_scores).transpose(1, 2)
        b = allowed.shape[0]
        return (dq.mul_(ctx.scale).view(b, -1, *dq.shape[1:]), dk.view(b, -1, *dk.shape[1:]),
                dv.view(b, -1, *dv.shape[1:]), None, None, None)

    @staticmethod
    def weights(qs: torch.Tensor, k: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """softmax over keys of the scores with blocked keys at the dtype's minimum.

        qs = q * scale: [r * heads, Lq, hd]; k: [r * heads, Lk, hd]; allowed: [r, 1, Lq, Lk].  -> [r * heads, Lq, Lk]"""
        scores = torch.bmm(qs, k.transpose(1, 2))
        blocked = allowed.logical_not().to(scores.dtype).mul_(torch.finfo(scores.dtype).min)  # [r, 1, Lq, Lk]
        scores.view(allowed.shape[0], -1, *scores.shape[1:]).add_(blocked)
        return scores.softmax(-1)

    @staticmethod
    def chunks(q: torch.Tensor, k: torch.Tensor) -> list[tuple[slice, slice]]:
        """Batch-row slices of about ATTENTION_CHUNK_BYTES of scores, and the same rows of [B * heads] tensors."""
        b, heads, lq, _ = q.shape
        per_row = heads * lq * k.shape[-2] * q.element_size()
        step = max(1, ATTENTION_CHUNK_BYTES // per_row)
        return [(slice(i, min(i + step, b)), slice(i * heads, min(i + step, b) * heads)) for i in range(0, b, step)]

    @staticmethod
    def blocks(allowed: torch.Tensor) -> list[tuple[slice, int]]:
        """QUERY_BLOCKS query slices, each with how many leading keys some query of it may attend to."""
        lq, lk = allowed.shape[-2:]
        reach = allowed.any(0)[0]  # [Lq, Lk]
        needed = lk - reach.flip(-1).to(torch.uint8).argmax(-1)  # [Lq]: 1 + the last key each query may see
        size = -(-lq // QUERY_BLOCKS)
        return [(slice(i, min(i + size, lq)), int(needed[i:i + size].max())) for i in range(0, lq, size)]


MLP_CHUNK_ROWS = 4096  # RecomputedMLP computes this many tokens' [4H] hidden activations at a time


class RecomputedMLP(torch.autograd.Function):
    """A GPT2MLP's c_proj(act(c_fc(y))) that keeps only y for the backward pass and recomputes c_fc and the
    activation there, MLP_CHUNK_ROWS tokens at a time in both passes: no [N, 4H] hidden activation is held
    from the forward to the backward, nor built whole, at the cost of one more [N, H] x [H, 4H] product.
    Values are the plain expression's; gradients are up to the summation order of the weight gradients over
    chunks (tests compare them). Follows the forward's autocast.
    y: [N, H]; the weights are transformers Conv1D's ([in, out]).  -> [N, H]
    """

    @staticmethod
    def forward(ctx, y, fc_weight, fc_bias, proj_weight, proj_bias, act):
        ctx.act, ctx.autocast = act, (torch.is_autocast_enabled(y.device.type),
                                      torch.get_autocast_dtype(y.device.type))
        ctx.save_for_backward(y, fc_weight, fc_bias, proj_weight, proj_bias)
        outs = [torch.addmm(proj_bias, act(torch.addmm(fc_bias, y[rows], fc_weight)), proj_weight)
                for rows in RecomputedMLP.chunks(y)]
        return outs[0] if len(outs) == 1 else torch.cat(outs)

    @staticmethod
    def backward(ctx, grad):
        y, fc_weight, fc_bias, proj_weight, proj_bias = ctx.saved_tensors
        enabled, dtype = ctx.autocast
        weights = (fc_weight, fc_bias, proj_weight, proj_bias)
        wanted = [w for w in weights if w.requires_grad]
        totals = [torch.zeros_like(w) for w in wanted]
        dy = torch.empty_like(y) if y.requires_grad else None
        for rows in RecomputedMLP.chunks(y):
            with torch.enable_grad(), torch.autocast(y.device.type, dtype=dtype, enabled=enabled):
                y_ = y[rows].detach().requires_grad_(y.requires_grad)
                out = torch.addmm(proj_bias, ctx.act(torch.addmm(fc_bias, y_, fc_weight)), proj_weight)
            grads = torch.autograd.grad(out, ([y_] if dy is not None else []) + wanted, grad[rows])
            if dy is not None:
                dy[rows], grads = grads[0], grads[1:]
            for total, g in zip(totals, grads):
                total += g
        per_weight = iter(totals)
        return (dy, *(next(per_weight) if w.requires_grad else None for w in weights), None)

    @staticmethod
    def chunks(y: torch.Tensor) -> list[slice]:
        return [slice(i, min(i + MLP_CHUNK_ROWS, len(y))) for i in range(0, len(y), MLP_CHUNK_ROWS)]


def causal_mask(attention_mask: torch.Tensor, band: Optional[int] = None) -> torch.Tensor:
    """[B, L] (1 = valid) -> [B, 1, L, L] bool (True = may attend): causal over valid keys.

    A query with no valid key (left padding) attends to itself, so attention stays finite; valid
    queries always see themselves, so this changes nothing they compute. band: a query sees at most
    the `band` latest positions, itself included (what a sliding key/value cache computes).
    """
    n = attention_mask.shape[1]
    i = torch.arange(n, device=attention_mask.device)
    causal = i[None, :] <= i[:, None]  # [L, L]: key <= query
    if band is not None:
        causal &= i[None, :] > i[:, None] - band
    return (causal & attention_mask.bool()[:, None, :] | (i[None, :] == i[:, None]))[:, None]


def _linear(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """transformers' Conv1D (x @ weight + bias, weight [in, out]) as one addmm, without a module call
    (so module hooks do not run, and a layer swapped for nn.Linear, weight [out, in], would not fit)."""
    return torch.addmm(conv.bias, x.reshape(-1, x.shape[-1]), conv.weight).view(*x.shape[:-1], -1)


def layer_norm_args(ln: nn.LayerNorm) -> tuple:
    """F.layer_norm's arguments after the input, for a LayerNorm module."""
    return ln.normalized_shape, ln.weight, ln.bias, ln.eps


def _norm(ln: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """The LayerNorm module's computation, without a module call."""
    return F.layer_norm(x, *layer_norm_args(ln))


def _qkv(attn: nn.Module, y: torch.Tensor, queries: Optional[torch.Tensor | slice]) -> tuple[torch.Tensor, ...]:
    """Heads-shaped queries (at `queries` only, if given), keys and values of ln_1's output y [B, L, H]."""
    b, n, h = y.shape
    heads, hd = attn.num_heads, attn.head_dim
    weight, bias = attn.c_attn.weight, attn.c_attn.bias  # Conv1D: y @ weight + bias, weight [H, 3H]
    y2 = y.reshape(-1, h)
    if queries is None:  # [B * L, 3H] -> three [B, heads, L, hd] views
        return torch.addmm(bias, y2, weight).view(b, n, 3, heads, hd).permute(2, 0, 3, 1, 4).unbind(0)
    # keys/values for every token, queries (and all that follows) for the wanted ones
    k, v = torch.addmm(bias[h:], y2, weight[:, h:]).view(b, n, 2, heads, hd).permute(2, 0, 3, 1, 4).unbind(0)
    q = torch.addmm(bias[:h], y[:, queries].reshape(-1, h), weight[:, :h]).view(b, -1, heads, hd).transpose(1, 2)
    return q, k, v


def _attend(block: nn.Module, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
            allowed: torch.Tensor, training: bool, recompute_mlp: bool = False) -> torch.Tensor:
    """The rest of a GPT2Block after q/k/v: attention, projection, residual, MLP (RecomputedMLP in training
    with recompute_mlp).

    x: [B, Lq, H] residual stream at the queries; q: [B, heads, Lq, hd]; k, v: [B, heads, L, hd];
    allowed: [B, 1, Lq, L] bool.  -> [B, Lq, H]
    """
    attn, mlp = block.attn, block.mlp
    b, nq, h = x.shape
    p_attn = attn.attn_dropout.p if training else 0.0
    if p_attn > 0:  # CPU's fused attention has no dropout: attention with dropout, in batch chunks
        o = DroppedAttention.apply(q, k, v, allowed, p_attn, attn.scaling)
    else:
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, scale=attn.scaling)
    x = x + dropout(_linear(attn.c_proj, o.transpose(1, 2).reshape(b, nq, h)), attn.resid_dropout.p, training)
    y = _norm(block.ln_2, x)
    if recompute_mlp and training:
        hidden = RecomputedMLP.apply(y.reshape(-1, h), mlp.c_fc.weight, mlp.c_fc.bias, mlp.c_proj.weight,
                                     mlp.c_proj.bias, mlp.act).view(b, nq, h)
    else:
        hidden = _linear(mlp.c_proj, mlp.act(_linear(mlp.c_fc, y)))
    return x + dropout(hidden, mlp.dropout.p, training)


def _block(block: nn.Module, x: torch.Tensor, allowed: torch.Tensor, queries: Optional[torch.Tensor | slice],
           training: bool, recompute_mlp: bool) -> torch.Tensor:
    """One GPT2Block's computation (pre-LN attention + MLP) with its own weights; outputs at `queries` only."""
    q, k, v = _qkv(block.attn, _norm(block.ln_1, x), queries)
    return _attend(block, x if queries is None else x[:, queries], q, k, v, allowed, training, recompute_mlp)


def gpt2_forward(
    gpt: GPT2Model,
    x: torch.Tensor,  # [B, L, H] embedded tokens, position embedding added
    allowed: torch.Tensor,  # [B, 1, L, L] bool, True = may attend (causal_mask() or a head's own)
    queries: Optional[torch.Tensor | slice] = None,  # [Lq] int64 positions (or a slice) whose outputs are wanted
    recompute_mlp: bool = False,  # in training, recompute each MLP's hidden activations in the backward
) -> torch.Tensor:
    """The transformers GPT-2 stack's computation over its own weights.  -> [B, Lq, H] after ln_f.

    Tests check it against GPT2Model's forward. Two things make it faster to train: the last block
    computes queries, attention output and MLP only at `queries` (DT reads 1 token in 3), and dropout
    draws 16 bits per element. Dropout follows gpt.training. recompute_mlp trades one more product per
    block for not holding the [B, L, 4H] MLP activations until the backward (RecomputedMLP).
    """
    x = dropout(x, gpt.drop.p, gpt.training)
    last = len(gpt.h) - 1
    for i, block in enumerate(gpt.h):
        q = queries if i == last else None
        x = _block(block, x, allowed if q is None else allowed[:, :, q], q, gpt.training, recompute_mlp)
    return _norm(gpt.ln_f, x)


def gpt2_extend(
    gpt: GPT2Model,
    x: torch.Tensor,  # [R, n, H] the next n embedded tokens of each row, position embedding added
    allowed: torch.Tensor,  # [R, 1, n, filled + n] bool: what each new token may attend to
    keys: list[torch.Tensor],  # per block [R, heads, capacity, hd]: positions [0, filled) hold earlier tokens
    values: list[torch.Tensor],  # same layout
    filled: int,  # positions already in keys/values; the new tokens' go to [filled, filled + n)
) -> torch.Tensor:
    """gpt2_forward() for n more tokens with a left-to-right key/value cache.  -> [R, n, H] after ln_f

    (eval mode: no dropout). Writes the new tokens' keys and values into every block's buffers.
    """
    end = filled + x.shape[1]
    for i, block in enumerate(gpt.h):
        q, k, v = _qkv(block.attn, _norm(block.ln_1, x), None)
        keys[i][:, :, filled:end], values[i][:, :, filled:end] = k, v
        x = _attend(block, x, q, keys[i][:, :, :end], values[i][:, :, :end], allowed, False)
    return _norm(gpt.ln_f, x)


class StreamBlock(NamedTuple):
    """One GPT2Block's parameters for gpt2_stream(), read once instead of through module attributes at every
    call. They are the module's own tensors, so in-place updates (an optimizer step, load_state_dict, .to())
    show through."""

    ln_1: tuple  # F.layer_norm's (normalized_shape, weight, bias, eps)
    attn_weight: torch.Tensor  # [H, 3H] (Conv1D: y @ weight + bias)
    attn_bias: torch.Tensor  # [3H]
    proj_weight: torch.Tensor  # [H, H]
    proj_bias: torch.Tensor  # [H]
    ln_2: tuple
    fc_weight: torch.Tensor  # [H, 4H]
    fc_bias: torch.Tensor  # [4H]
    out_weight: torch.Tensor  # [4H, H]
    out_bias: torch.Tensor  # [H]
    act: nn.Module


def stream_block(block: nn.Module) -> StreamBlock:
    """A transformers GPT2Block's parameters as a StreamBlock."""
    attn, mlp = block.attn, block.mlp
    return StreamBlock(layer_norm_args(block.ln_1), attn.c_attn.weight, attn.c_attn.bias, attn.c_proj.weight,
                       attn.c_proj.bias, layer_norm_args(block.ln_2), mlp.c_fc.weight, mlp.c_fc.bias,
                       mlp.c_proj.weight, mlp.c_proj.bias, mlp.act)


class SlidingCache:
    """Keys and values of every block for the latest tokens of each batch row: a stream's memory.

    For a model whose tokens see only the `band` latest tokens (causal_mask(band=...)), fed `n` tokens
    per gpt2_stream() call. A ring of slots per row (a multiple of n, at least band + n - 1): each call
    writes its n tokens over the oldest ones in place, so nothing is shifted. A cleared row restarts at
    the slot the other rows write next, so rows that step together keep writing the same slots. Holds the
    model's blocks as StreamBlocks, the weights it streams through.
    """

    def __init__(self, gpt: GPT2Model, batch: int, band: int, n: int):
        heads, hd = gpt.config.n_head, gpt.config.n_embd // gpt.config.n_head
        weight = gpt.h[0].attn.c_attn.weight  # the cache lives where the model does, in its dtype
        device, dtype = weight.device, weight.dtype
        self.blocks = [stream_block(block) for block in gpt.h]
        self.ln_f = layer_norm_args(gpt.ln_f)
        self.heads, self.scaling = heads, gpt.h[0].attn.scaling
        self.band, self.n = band, n
        self.size = -(-(band + n - 1) // n) * n
        shape = (batch, heads, self.size, hd)
        self.keys = [torch.zeros(shape, device=device, dtype=dtype) for _ in gpt.h]  # per block [B, heads, size, hd]
        self.values = [torch.zeros(shape, device=device, dtype=dtype) for _ in gpt.h]
        # attention masks are additive (CPU attention takes a float mask faster than a bool one), in two parts:
        # per slot, 0 for a real token and the dtype's minimum for an empty slot or padding: finite, so a
        # padding token that sees nothing real still computes finite values, which no real token sees ...
        self.zero = torch.zeros((), device=device, dtype=dtype)
        self.unseen = torch.tensor(torch.finfo(dtype).min, device=device, dtype=dtype)
        self.key_bias = self.unseen.expand(batch, self.size).clone()  # [B, size]
        # ... and per write position p (size / n of them), which slots the n tokens written from p reach:
        # 0 for ages 0 (the token itself) to band - 1, -inf beyond
        query = torch.arange(0, self.size, n, device=device)[:, None] + torch.arange(n, device=device)
        age = (query[:, :, None] - torch.arange(self.size, device=device)) % self.size  # [size / n, n, size]
        self.reach_bias = torch.zeros(age.shape, device=device, dtype=dtype).masked_fill_(age >= band, -torch.inf)
        self.reach_bias = self.reach_bias[:, None]  # [size / n, 1 (heads), n, size]
        self.next = np.zeros(batch, dtype=np.int64)  # [B] slot of each row's next write (a multiple of n)
        self.clock = 0  # the slot the rows of the latest call write next

    def clear(self, rows: np.ndarray) -> None:
        """Forget the history of `rows` ([M] int64), e.g. at an episode start."""
        self.key_bias[torch.as_tensor(rows, device=self.key_bias.device)] = self.unseen
        self.next[rows] = self.clock

    def fill(self, keys: list[torch.Tensor], values: list[torch.Tensor], valid: torch.Tensor) -> None:
        """Start every row's stream after L tokens already computed (e.g. a prompt in one batched forward).

        keys, values: per block [B, heads, >= L, hd], positions 0 .. L - 1 of every row; valid: [B, L] bool, the
        tokens later ones may attend to. The ring takes the latest of them; the next call writes position L.
        """
        n_tok = valid.shape[1]
        if n_tok % self.n:
            raise ValueError(f"this cache takes {self.n} tokens per call; {n_tok} tokens do not end a call")
        kept = torch.arange(max(0, n_tok - self.size), n_tok, device=valid.device)  # positions the ring holds
        slots = kept % self.size
        for mine, theirs in ((self.keys, keys), (self.values, values)):
            for block, filled in zip(mine, theirs):
                block[:, :, slots] = filled[:, :, kept]
        self.key_bias[:] = self.unseen
        self.key_bias[:, slots] = torch.where(valid[:, kept], self.zero, self.unseen)
        self.clock = n_tok % self.size
        self.next[:] = self.clock

    def reorder(self, order: np.ndarray | torch.Tensor) -> None:
        """Row i takes what row order[i] held ([B'] int64: a permutation, or any rows, repeated or dropped)."""
        index = torch.as_tensor(order, device=self.key_bias.device)
        self.keys = [k.index_select(0, index) for k in self.keys]
        self.values = [v.index_select(0, index) for v in self.values]
        self.key_bias = self.key_bias.index_select(0, index)
        self.next = self.next[index.cpu().numpy()]


def gpt2_stream(
    x: torch.Tensor,  # [M, n, H] the next n embedded tokens of each row, position embedding added
    valid: torch.Tensor,  # [M, n] bool: real token (False: padding, never attended to by others)
    cache: SlidingCache,  # keys/values of earlier tokens; updated in place
) -> torch.Tensor:
    """Output (after ln_f) at the last of the n new tokens, through the cache's blocks.  -> [M, H]
    (eval mode: no dropout)

    The M batch rows are the cache's first M rows (SlidingCache.reorder puts the rows a caller steps
    there), so the cache is read and written through views. Every block writes the new tokens'
    keys/values over the row's oldest slots and attends over the ring, each token to the cache.band
    latest tokens (itself included); the last block computes only the last token. Exact: the arithmetic
    of gpt2_forward() with causal_mask(band=cache.band) over the whole history, up to float summation
    order. The residual stream stays [M * n, H], so each projection is one addmm.
    """
    m, n, h = x.shape
    if n != cache.n:
        raise ValueError(f"this cache takes {cache.n} tokens per call; got {n}")
    dev = x.device
    every, rows = m == len(cache.next), slice(0, m)
    start = cache.next[rows]  # [M]
    p0 = int(start[0])
    aligned = bool((start == p0).all())  # the common case: the rows write the same slots
    bias = torch.where(valid, cache.zero, cache.unseen)  # [M, n]
    if aligned:
        at, pick = slice(p0, p0 + n), rows
        reach = cache.reach_bias[p0 // n]  # [1, n, size]
    else:
        at = torch.as_tensor(start, device=dev)[:, None] + torch.arange(n, device=dev)  # [M, n]
        pick = torch.arange(m, device=dev)[:, None]
        reach = cache.reach_bias[torch.as_tensor(start // n, device=dev)]  # [M, 1, n, size]
    cache.key_bias[pick, at] = bias
    allowed = reach + cache.key_bias[rows][:, None, None]  # [M, 1, n, size]
    heads, last = cache.heads, len(cache.blocks) - 1
    x = x.reshape(m * n, h)
    for i, (ln_1, wa, ba, wp, bp, ln_2, wf, bf, wo, bo, act) in enumerate(cache.blocks):
        qkv = torch.addmm(ba, F.layer_norm(x, *ln_1), wa).view(m, n, 3, heads, -1)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # [M, heads, n, hd] each
        keys, values = cache.keys[i], cache.values[i]
        if aligned:
            keys[pick, :, at], values[pick, :, at] = k, v
        else:
            keys[pick, :, at], values[pick, :, at] = k.transpose(1, 2), v.transpose(1, 2)
        if not every:
            keys, values = keys[rows], values[rows]
        mask = allowed
        if i == last:  # only the last token's output is wanted
            q, mask, x = q[:, :, -1:], allowed[:, :, -1:], x.view(m, n, h)[:, -1]
        o = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask, scale=cache.scaling)
        x = torch.addmm(bp, o.transpose(1, 2).reshape(-1, h), wp).add_(x)
        x = torch.addmm(bo, act(torch.addmm(bf, F.layer_norm(x, *ln_2), wf)), wo).add_(x)
    cache.next[rows] = (start + n) % cache.size
    if aligned and every:  # a call for every row sets the slot a cleared row restarts at
        cache.clock = (p0 + n) % cache.size
    return F.layer_norm(x, *cache.ln_f)


def gpt2_init(module: nn.Module, std: float = 0.02) -> None:
    """GPT-2's initialisation for a head's own layers: N(0, std) weights, zero biases, unit LayerNorm.

    Matters for the timestep table: PyTorch's default N(0, 1) leaves steps the data rarely reaches as
    large random vectors that swamp the token; at std 0.02 an unseen step adds next to nothing.
    """
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, mean=0.0, std=std)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
