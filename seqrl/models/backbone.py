"""The transformers GPT-2 stack over already-embedded tokens (no word or absolute position embeddings in use)."""

from __future__ import annotations

from typing import Optional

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


class DroppedAttention(torch.autograd.Function):
    """softmax(mask(q k^T * scale)) with dropout (`dropout`'s bits and rate), @ v: the values and gradients of
    the plain expression, without keeping [B, heads, Lq, Lk] float tensors for the backward pass.

    Both passes run a few batch rows at a time (ATTENTION_CHUNK_BYTES). The backward recomputes each chunk's
    forward under autograd and differentiates it, so its gradients are the plain expression's, bit for bit;
    between the passes only the dropout's keep mask (one byte per weight) is kept.
    q: [B, heads, Lq, hd]; k, v: [B, heads, Lk, hd]; allowed: [B, 1, Lq, Lk] bool.  -> [B, heads, Lq, hd]
    """

    @staticmethod
    def forward(ctx, q, k, v, allowed, p, scale):
        b, heads, lq, _ = q.shape
        keep = dropout_keep(torch.Size((b, heads, lq, k.shape[2])), p, q.device)
        inv = dropout_scale(p)
        out = torch.empty_like(q)
        for rows in DroppedAttention.chunks(q, k):
            out[rows] = DroppedAttention.attend(q[rows], k[rows], v[rows], allowed[rows], keep[rows], inv, scale)
        ctx.save_for_backward(q, k, v, allowed, keep)
        ctx.scale, ctx.inv = scale, inv
        return out

    @staticmethod
    def backward(ctx, grad):
        q, k, v, allowed, keep = ctx.saved_tensors
        dq, dk, dv = torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)
        for rows in DroppedAttention.chunks(q, k):
            with torch.enable_grad():
                qc, kc, vc = (x[rows].detach().requires_grad_() for x in (q, k, v))
                out = DroppedAttention.attend(qc, kc, vc, allowed[rows], keep[rows], ctx.inv, ctx.scale)
                dq[rows], dk[rows], dv[rows] = torch.autograd.grad(out, (qc, kc, vc), grad[rows])
        return dq, dk, dv, None, None, None

    @staticmethod
    def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor, keep: torch.Tensor,
               inv: float, scale: float) -> torch.Tensor:
        """The plain expression on a chunk, with `dropout`'s arithmetic (weights * keep-as-float * 1/(1-p))."""
        scores = (q @ k.transpose(-1, -2)) * scale
        weights = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min).softmax(-1)
        return (weights * keep.to(weights.dtype).mul_(inv)) @ v

    @staticmethod
    def chunks(q: torch.Tensor, k: torch.Tensor) -> list[slice]:
        b, heads, lq, _ = q.shape
        per_row = heads * lq * k.shape[2] * q.element_size()
        step = max(1, ATTENTION_CHUNK_BYTES // per_row)
        return [slice(i, min(i + step, b)) for i in range(0, b, step)]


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


def _norm(ln: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """The LayerNorm module's computation, without a module call (the stream runs ~10 per env step)."""
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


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
            allowed: torch.Tensor, training: bool) -> torch.Tensor:
    """The rest of a GPT2Block after q/k/v: attention, projection, residual, MLP.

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
    return x + dropout(_linear(mlp.c_proj, mlp.act(_linear(mlp.c_fc, _norm(block.ln_2, x)))), mlp.dropout.p, training)


def _block(block: nn.Module, x: torch.Tensor, allowed: torch.Tensor, queries: Optional[torch.Tensor | slice],
           training: bool) -> torch.Tensor:
    """One GPT2Block's computation (pre-LN attention + MLP) with its own weights; outputs at `queries` only."""
    q, k, v = _qkv(block.attn, _norm(block.ln_1, x), queries)
    return _attend(block, x if queries is None else x[:, queries], q, k, v, allowed, training)


def gpt2_forward(
    gpt: GPT2Model,
    x: torch.Tensor,  # [B, L, H] embedded tokens, position embedding added
    allowed: torch.Tensor,  # [B, 1, L, L] bool, True = may attend (causal_mask() or a head's own)
    queries: Optional[torch.Tensor | slice] = None,  # [Lq] int64 positions (or a slice) whose outputs are wanted
) -> torch.Tensor:
    """The transformers GPT-2 stack's computation over its own weights.  -> [B, Lq, H] after ln_f.

    Tests check it against GPT2Model's forward. Two things make it faster to train: the last block
    computes queries, attention output and MLP only at `queries` (DT reads 1 token in 3), and dropout
    draws 16 bits per element. Dropout follows gpt.training.
    """
    x = dropout(x, gpt.drop.p, gpt.training)
    last = len(gpt.h) - 1
    for i, block in enumerate(gpt.h):
        q = queries if i == last else None
        x = _block(block, x, allowed if q is None else allowed[:, :, q], q, gpt.training)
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


class SlidingCache:
    """Keys and values of every block for the latest tokens of each batch row: a stream's memory.

    For a model whose tokens see only the `band` latest tokens (causal_mask(band=...)), fed `n` tokens
    per gpt2_stream() call. A ring of slots per row (a multiple of n, at least band + n - 1): each call
    writes its n tokens over the oldest ones in place, so nothing is shifted. A cleared row restarts at
    the slot the other rows write next, so rows that step together keep writing the same slots.
    """

    def __init__(self, gpt: GPT2Model, batch: int, band: int, n: int):
        heads, hd = gpt.config.n_head, gpt.config.n_embd // gpt.config.n_head
        weight = gpt.h[0].attn.c_attn.weight  # the cache lives where the model does, in its dtype
        device, dtype = weight.device, weight.dtype
        self.band, self.n = band, n
        self.size = -(-(band + n - 1) // n) * n
        shape = (batch, heads, self.size, hd)
        self.keys = [torch.zeros(shape, device=device, dtype=dtype) for _ in gpt.h]  # per block [B, heads, size, hd]
        self.values = [torch.zeros(shape, device=device, dtype=dtype) for _ in gpt.h]
        self.valid = torch.zeros(batch, self.size, dtype=torch.bool, device=device)  # [B, size]: a real token
        self.next = np.zeros(batch, dtype=np.int64)  # [B] slot of each row's next write (a multiple of n)
        self.clock = 0  # the slot the rows of the latest call write next
        # which slots the n tokens written from slot p see, for each of the size / n write positions p:
        # age 0 is the token itself, ages below band its reach (when the slot holds a real token)
        query = torch.arange(0, self.size, n, device=device)[:, None] + torch.arange(n, device=device)
        age = (query[:, :, None] - torch.arange(self.size, device=device)) % self.size  # [size / n, n, size]
        self.reach, self.itself = age < band, age == 0

    def clear(self, rows: np.ndarray) -> None:
        """Forget the history of `rows` ([M] int64), e.g. at an episode start."""
        self.valid[torch.as_tensor(rows, device=self.valid.device)] = False
        self.next[rows] = self.clock


def gpt2_stream(
    gpt: GPT2Model,
    x: torch.Tensor,  # [M, n, H] the next n embedded tokens of each row, position embedding added
    valid: torch.Tensor,  # [M, n] bool: real token (False: padding, never attended to by others)
    cache: SlidingCache,  # keys/values of earlier tokens; updated in place
    rows: Optional[np.ndarray] = None,  # [M] int64 cache rows of the M batch rows (None: all, in order)
) -> torch.Tensor:
    """Output (after ln_f) at the last of the n new tokens.  -> [M, H]   (eval mode: no dropout)

    Every block writes the new tokens' keys/values over the row's oldest slots and attends over the
    ring, each token to the cache.band latest tokens (itself included); the last block computes only
    the last token. Exact: the arithmetic of gpt2_forward() with causal_mask(band=cache.band) over
    the whole history, up to float summation order.
    """
    m, n, _ = x.shape
    if n != cache.n:
        raise ValueError(f"this cache takes {cache.n} tokens per call; got {n}")
    dev = x.device
    start = cache.next if rows is None else cache.next[rows]  # [M]
    p0 = int(start[0])
    aligned = bool((start == p0).all())  # the common case: the rows write the same slots
    pick = slice(None) if rows is None else torch.as_tensor(rows, device=dev)  # rows of the cache
    if aligned:
        at = slice(p0, p0 + n)
        cache.valid[pick, at] = valid
        reach, itself = cache.reach[p0 // n], cache.itself[p0 // n]  # [n, size]
    else:
        at = torch.as_tensor(start, device=dev)[:, None] + torch.arange(n, device=dev)  # [M, n]
        pick = torch.arange(m, device=dev) if rows is None else pick
        cache.valid[pick[:, None], at] = valid
        which = torch.as_tensor(start // n, device=dev)
        reach, itself = cache.reach[which], cache.itself[which]  # [M, n, size]
    allowed = (reach & cache.valid[pick][:, None] | itself)[:, None]  # [M, 1, n, size]
    last = len(gpt.h) - 1
    for i, block in enumerate(gpt.h):
        q, k, v = _qkv(block.attn, _norm(block.ln_1, x), None if i < last else slice(n - 1, None))
        keys, values = cache.keys[i], cache.values[i]
        if aligned:
            keys[pick, :, at], values[pick, :, at] = k, v
        else:
            keys[pick[:, None], :, at], values[pick[:, None], :, at] = k.transpose(1, 2), v.transpose(1, 2)
        x = _attend(block, x if i < last else x[:, -1:], q, keys[pick], values[pick],
                    allowed if i < last else allowed[:, :, -1:], False)
    cache.next[slice(None) if rows is None else rows] = (start + n) % cache.size
    if aligned and m == cache.valid.shape[0]:  # a call for every row sets the slot a cleared row restarts at
        cache.clock = (p0 + n) % cache.size
    return _norm(gpt.ln_f, x[:, -1])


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
