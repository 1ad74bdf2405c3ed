"""Trajectory Transformer (Janner et al., 2021): a GPT over discretized transition tokens.

Each step t becomes D = obs_dim + act_dim + 2 tokens: every observation dimension, every action
dimension, the reward (plus the termination penalty on a terminating step) and the value
V_t = sum_{t' > t} discount^(t'-t-1) r_t', each binned per column (`seqrl.data.tokenizers`). Column j's
bins have their own embeddings; the output layer is one linear map per predicted column, so the logits
of a position are the N bins of the column that comes next. As in the paper's code, value tokens are
never attended to as keys (the planner fills them with a placeholder in the real context).

With `attention_band` N, a token sees only the N * D latest tokens and no position embedding: what it
computes does not depend on where its window starts, so the planner streams tokens through a sliding
key/value cache (`prefill`, `stream_logits`) instead of recomputing the window when it moves.

Planning (beam search) lives beside the model in `seqrl.policies.tt`; this module only runs the GPT.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from seqrl.data.spec import DataSpec
from seqrl.data.tokenizers import Discretizer
from seqrl.data.windows import Batch, FlatEpisodes
from seqrl.errors import SeqrlError
from seqrl.models.actions import UnitActions
from seqrl.models.backbone import SlidingCache, gpt2_backbone, gpt2_extend, gpt2_forward, gpt2_init, gpt2_stream
from seqrl.models.base import HeadModel, HeadOutput
from seqrl.models.tt_config import TTConfig


class TrajectoryTransformer(HeadModel):
    """The TT head: per-column bin embeddings, a GPT-2 stack and one output layer per predicted column."""

    def __init__(self, cfg: TTConfig, spec: DataSpec):
        if spec.is_image:
            raise SeqrlError(f"--algo tt makes one token per observation dimension, which images of shape "
                             f"{tuple(spec.obs_shape)} do not fit; use dt, rvs-r, bc or bc with --top-percent")
        if spec.discrete:
            raise SeqrlError("--algo tt needs continuous actions (the data has discrete ones)")
        super().__init__(cfg, spec)
        d, n, h = self.transition_dim, cfg.num_bins, cfg.embed_dim
        # the discretizer, fitted on the training data by prepare() and saved with the weights
        self.register_buffer("bin_edges", torch.zeros(d, n + 1, dtype=torch.float64))
        self.register_buffer("bin_centres", torch.zeros(d, n, dtype=torch.float64))
        self.embed_token = nn.Embedding(d * n, h)  # column j's bin b is row j * N + b
        self.head = nn.Parameter(torch.empty(d, h, n))  # [D, H, N]: one output layer per predicted column
        gpt2_init(self.embed_token)
        nn.init.normal_(self.head, std=0.02)
        self.gpt = gpt2_backbone(h, cfg.n_layer, cfg.n_head, cfg.dropout, "gelu", cfg.context_len * d,
                                 cfg.attn_dropout)
        w = torch.ones(d)
        w[spec.obs_dim:spec.obs_dim + spec.act_dim] = cfg.action_weight
        w[-2], w[-1] = cfg.reward_weight, cfg.value_weight
        self.register_buffer("column_weights", w, persistent=False)  # [D] loss weight of each target column
        self.units = UnitActions(spec)  # for action_mse in the units the other heads report it in

    @property
    def transition_dim(self) -> int:
        return self.spec.obs_dim + self.spec.act_dim + 2

    @property
    def band(self) -> Optional[int]:
        """Tokens each token sees (attention_band * D), or None: the whole window."""
        return self.cfg.attention_band * self.transition_dim if self.cfg.attention_band else None

    @property
    def discretizer(self) -> Discretizer:
        return Discretizer(self.bin_edges, self.bin_centres, self.cfg.discretization)

    def prepare(self, flat: FlatEpisodes) -> None:
        """Fit the per-column bins on every transition of the training data."""
        if flat.values is None or (flat.discount, flat.termination_penalty) != (self.cfg.discount,
                                                                            self.cfg.termination_penalty):
            raise SeqrlError("TT needs FlatEpisodes(data, discount=cfg.discount, "
                             "termination_penalty=cfg.termination_penalty)")
        joined = torch.cat([flat.observations, flat.actions, self._rewards(flat.rewards, flat.terminations)[:, None],
                            flat.values[:, None]], dim=1)
        disc = Discretizer.fit(joined, self.cfg.num_bins, self.cfg.discretization)
        self.bin_edges.copy_(disc.edges)
        self.bin_centres.copy_(disc.centres)

    def _rewards(self, rewards: torch.Tensor, terminations: torch.Tensor) -> torch.Tensor:
        return rewards + self.cfg.termination_penalty * terminations.to(rewards.dtype)

    def transitions(self, batch: Batch) -> torch.Tensor:
        """Batch windows -> [B, K, D] the values the tokens bin (obs, action, reward, value)."""
        rewards = self._rewards(batch.rewards, batch.terminations)
        return torch.cat([batch.observations, batch.actions, rewards[..., None], batch.values[..., None]], dim=-1)

    def tokenize(self, batch: Batch) -> torch.Tensor:
        """Batch windows -> [B, K * D] bin indices (transition-major: obs, action, reward, value)."""
        joined = self.transitions(batch)  # [B, K, D]
        return self.discretizer.encode(joined).reshape(joined.shape[0], -1)

    # ---------------------------------------------------------------- the GPT

    def attention_mask(self, q_index: torch.Tensor, k_index: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        """Boolean [R, 1, Lq, Lk] (True = may attend): causal, within the band, valid keys only, never a value
        token.

        q_index [Lq], k_index [Lk]: sequence positions (column = index % D); key_valid: [R, Lk] bool.
        A query with no key left (left padding) attends to itself only, so attention stays finite.
        """
        d = self.transition_dim
        allowed = (k_index[None, :] <= q_index[:, None]) & (k_index % d != d - 1)[None, :]  # [Lq, Lk]
        if self.band is not None:
            allowed &= k_index[None, :] > q_index[:, None] - self.band
        allowed = allowed[None] & key_valid[:, None, :]  # [R, Lq, Lk]
        alone = ~allowed.any(-1, keepdim=True) & (k_index[None, None, :] == q_index[None, :, None])
        return (allowed | alone)[:, None]

    def positions(self, index: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
        """[R, L] int64 position-embedding index of positions index [L] in rows whose first real token is at
        first [R]: the distance from it (0 on the left padding), or 0 everywhere for a banded model."""
        if self.band is not None:
            return torch.zeros(len(first), len(index), dtype=torch.int64, device=index.device)
        return (index[None] - first[:, None]).clamp(min=0)

    def logits(
        self,
        tokens: torch.Tensor,  # [R, L] bin indices at sequence positions start .. start + L - 1
        start: int,  # sequence position of tokens[:, 0]; a position's column is position % D
        positions: torch.Tensor,  # [R, L] int64 position-embedding index of each token
        mask: torch.Tensor,  # [R, 1, L, L] bool from attention_mask()
    ) -> torch.Tensor:
        """Next-token logits over the N bins of the column each position predicts.  -> [R, L, N]"""
        cols = torch.arange(start, start + tokens.shape[1], device=tokens.device) % self.transition_dim  # [L]
        x = self._embed(tokens, cols) + self.gpt.wpe(positions)  # [R, L, H]
        out = gpt2_forward(self.gpt, x, mask, recompute_mlp=self.cfg.recompute_mlp)  # [R, L, H]
        return self._project(out, cols)

    def cached_logits(
        self,
        tokens: torch.Tensor,  # [R, L] bins of the positions after those already in `kv`
        start: int,  # sequence position of tokens[:, 0]
        positions: torch.Tensor,  # [R, L] position-embedding indices
        mask: torch.Tensor,  # [R, 1, L, kv.length + L] bool from attention_mask()
        kv: "KVBuffer",  # keys/values of the earlier positions; the new ones are written into it
    ) -> torch.Tensor:
        """logits() for inference with a key/value cache, through the same GPT-2 blocks' weights.
        (The planner's fast path; tests check it against logits() and GPT2Model's own forward.)  -> [R, L, N]"""
        if self.training:
            raise RuntimeError("cached_logits is for inference: call model.eval() (it runs no dropout)")
        cols = torch.arange(start, start + tokens.shape[1], device=tokens.device) % self.transition_dim  # [L]
        x = self._embed(tokens, cols) + self.gpt.wpe(positions)  # [R, L, H]
        out = gpt2_extend(self.gpt, x, mask, kv.keys, kv.values, kv.length)
        kv.length += tokens.shape[1]
        return self._project(out, cols)

    def prefill(self, tokens: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, SlidingCache]:
        """Start streaming R sequences through a banded model: one forward over their tokens so far.

        tokens: [R, T] bins at positions 0 .. T - 1 (left-padded); first: [R] position of each row's first real
        token (a multiple of D). Returns the next position's logits [R, N] and the cache of the band's latest
        tokens, for stream_logits().
        """
        if self.band is None:
            raise SeqrlError("streaming needs a TT trained with --attention-band")
        d, (r, t) = self.transition_dim, tokens.shape
        index = torch.arange(t, device=tokens.device)
        valid = index[None] >= first[:, None]  # [R, T]
        kv = KVBuffer(self, r, t, tokens.device)
        logits = self.cached_logits(tokens, 0, self.positions(index, first), self.attention_mask(index, index, valid),
                                    kv)
        cache = SlidingCache(self.gpt, r, self.band, 1)
        cache.fill(kv.keys, kv.values, valid & (index % d != d - 1))
        return logits[:, -1], cache

    def stream_logits(
        self,
        token: torch.Tensor,  # [R] bins of the next position in every row (after those in the cache)
        column: int,  # that position's column
        cache: SlidingCache,  # from prefill(); the token's keys and values are written into it
    ) -> torch.Tensor:
        """Logits over the bins of the column after `column`, through the sliding cache.  -> [R, N]

        Computes what logits() computes for the last position of a window that holds the token's reach; a
        value token is stored as never attended to."""
        x = self._embed(token, column) + self.gpt.wpe.weight[0]  # [R, H]
        valid = torch.full((len(token), 1), column != self.transition_dim - 1, device=token.device)
        hidden = gpt2_stream(x[:, None], valid, cache)  # [R, H]
        return hidden @ self.head[(column + 1) % self.transition_dim].to(hidden.dtype)

    def _embed(self, tokens: torch.Tensor, cols: torch.Tensor | int) -> torch.Tensor:
        """tokens [R, L] (or [R]) bins of columns cols [L] (or one column) -> [R, L, H] (or [R, H])."""
        return self.embed_token(tokens + cols * self.cfg.num_bins)

    def _project(self, hidden: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
        """hidden [R, L, H] at positions of columns cols [L] -> logits [R, L, N] of the next columns."""
        w = self.head[(cols + 1) % self.transition_dim]  # [L, H, N]
        return torch.bmm(hidden.transpose(0, 1), w.to(hidden.dtype)).transpose(0, 1)

    def forward(self, batch: Batch) -> HeadOutput:
        """Weighted next-token cross-entropy over the valid tokens of the windows; metrics: the action and value
        tokens' cross-entropy, and action_mse, the squared error in [-1, 1] units of the most likely bin's
        centre at each action token (the heads' common action error)."""
        d = self.transition_dim
        joined = self.transitions(batch)  # [B, K, D]
        tokens = self.discretizer.encode(joined).reshape(joined.shape[0], -1)  # [B, K*D]
        valid = batch.attention_mask.bool().repeat_interleave(d, dim=1)  # [B, K*D]
        inp, target = tokens[:, :-1], tokens[:, 1:]
        index = torch.arange(inp.shape[1], device=inp.device)
        positions = self.positions(index, (~valid).sum(1))  # left padding is whole transitions
        logits = self.logits(inp, 0, positions, self.attention_mask(index, index, valid[:, :-1]))
        ce = F.cross_entropy(logits.float().reshape(-1, self.cfg.num_bins), target.reshape(-1), reduction="none")
        m = (valid[:, 1:] & valid[:, :-1]).reshape(-1).float()
        cols = ((index + 1) % d).repeat(len(tokens))  # the column each target token belongs to
        loss = (ce * self.column_weights[cols] * m).sum() / m.sum().clamp(min=1)
        act = (cols >= self.spec.obs_dim) & (cols < self.spec.obs_dim + self.spec.act_dim)
        metrics = {"action_ce": (ce * m * act).sum().detach() / (m * act).sum().clamp(min=1),
                   "value_ce": (ce * m * (cols == d - 1)).sum().detach() / (m * (cols == d - 1)).sum().clamp(min=1),
                   "action_mse": self._action_mse(logits.detach(), joined, cols, m * act)}
        return HeadOutput(loss=loss, metrics=metrics)

    def _action_mse(self, logits: torch.Tensor, joined: torch.Tensor, cols: torch.Tensor,
                    weight: torch.Tensor) -> torch.Tensor:
        """Squared error in [-1, 1] units of the argmax bins' centres at the action tokens with weight 1.

        logits [B, L - 1, N]; joined [B, K, D] true values; cols, weight [B * (L - 1)] per target token. The
        picked tokens are whole steps' actions in order (a valid step's action tokens all follow a valid
        token), so they group into [n, act_dim] rows for UnitActions."""
        pick = weight.bool()
        if not pick.any():
            return joined.new_zeros(())
        predicted = self.bin_centres[cols[pick], logits.reshape(-1, logits.shape[-1]).argmax(-1)[pick]]
        true = joined.reshape(len(joined), -1)[:, 1:].reshape(-1)[pick]
        predicted, true = (self.units.to_unit(x.float().view(-1, self.spec.act_dim)) for x in (predicted, true))
        return ((predicted - true) ** 2).mean()


class KVBuffer:
    """Preallocated keys and values of every block for R rows, filled left to right."""

    def __init__(self, model: TrajectoryTransformer, rows: int, capacity: int, device: torch.device):
        cfg = model.cfg
        hd, dtype = cfg.embed_dim // cfg.n_head, model.head.dtype
        shape = (rows, cfg.n_head, capacity, hd)  # per block [R, heads, capacity, hd], filled left to right
        self.keys = [torch.empty(shape, device=device, dtype=dtype) for _ in range(cfg.n_layer)]
        self.values = [torch.empty(shape, device=device, dtype=dtype) for _ in range(cfg.n_layer)]
        self.length = 0  # positions filled

    def select(self, rows: torch.Tensor) -> None:
        """Keep (and repeat) rows: rows [R'] indices."""
        self.keys = [k.index_select(0, rows) for k in self.keys]
        self.values = [v.index_select(0, rows) for v in self.values]
