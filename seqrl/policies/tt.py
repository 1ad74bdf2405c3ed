"""Trajectory Transformer rollout policy: the paper's beam-search planner, beside the model, not in it.

Per env step: copy the real context into `beam_width` beams; for each of `horizon` imagined steps,
expand every beam `n_expand` times, sample its action tokens (bins filtered by `cdf_act` / `k_act`),
read the expected reward and value from the model's distributions over their bins, score each beam by
sum_t discount^t r_t + discount^(t+1) V_t, keep the best `beam_width` per env, and imagine the next
observation (top-`k_obs` tokens). The plan of the best beam is returned; its first action is taken.

All beams of all envs run in one batched forward per token. The model sees a window of at most
plan_window * D - 1 tokens, cropped by whole transitions as the sequence grows (the paper's rule).
`TokenWindow` runs it with a key/value cache: it feeds only the new token while the window start stays
put and recomputes the window in one batched pass when it moves, so the cached path computes exactly
what the uncached one (`use_cache=False`: the full forward over the whole window every token) computes.
For a model trained with an attention band, `TokenStream` computes each token once, through a sliding
key/value cache, however far the plan slides: the same as the uncached window, whose crop always holds
a banded token's reach (TTConfig checks it).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np
import torch

from seqrl.models.tt import KVBuffer, TrajectoryTransformer, TTConfig
from seqrl.policies.base import EpisodeSeeded


def planner_settings(model: TrajectoryTransformer, **overrides: Any) -> TTConfig:
    """The model's saved planner settings with the given (not None) overrides, validated like the config."""
    return dataclasses.replace(model.cfg, **{k: v for k, v in overrides.items() if v is not None})


class TokenWindow:
    """R token sequences ending at one common position, each model call on a window cropped by whole
    transitions to at most `max_block` tokens; keeps a key/value cache while the window start stays."""

    def __init__(self, model: TrajectoryTransformer, tokens: torch.Tensor, first: torch.Tensor, max_block: int,
                 use_cache: bool = True):
        self.model, self.max_block, self.use_cache = model, max_block, use_cache
        self.tokens = tokens  # [R, T] left-padded; position i has column i % D
        self.first = first  # [R] position of each row's first real token (a multiple of D)
        self.kv: Optional[KVBuffer] = None
        self.starts: Optional[torch.Tensor] = None  # [R] window starts of the cached computation
        self.lo = 0  # first position held in the cache

    def window_starts(self) -> torch.Tensor:
        """[R] the paper's crop: drop whole transitions until at most max_block tokens remain."""
        d = self.model.transition_dim
        excess = (self.tokens.shape[1] - self.first - self.max_block).clamp(min=0)
        return self.first + (excess + d - 1) // d * d

    def next_logits(self) -> torch.Tensor:
        """Logits over the bins of the next position's column.  -> [R, N]"""
        t = self.tokens.shape[1]
        starts = self.window_starts()
        if self.kv is None or not torch.equal(starts, self.starts):  # (re)compute the whole window
            self.lo, self.starts = int(starts.min()), starts
            keys = torch.arange(self.lo, t, device=self.tokens.device)
            mask = self.model.attention_mask(keys, keys, keys[None] >= starts[:, None])
            positions = self.model.positions(keys, starts)
            if not self.use_cache:
                return self.model.logits(self.tokens[:, self.lo:], self.lo, positions, mask)[:, -1].float()
            self.kv = KVBuffer(self.model, len(self.tokens), self.max_block, self.tokens.device)
            q0 = self.lo
        else:  # feed only the positions after the cached ones
            q0 = self.lo + self.kv.length
            keys = torch.arange(self.lo, t, device=self.tokens.device)
            mask = self.model.attention_mask(keys[q0 - self.lo:], keys, keys[None] >= starts[:, None])
            positions = self.model.positions(keys[q0 - self.lo:], starts)
        logits = self.model.cached_logits(self.tokens[:, q0:], q0, positions, mask, self.kv)
        return logits[:, -1].float()

    def append(self, token: torch.Tensor) -> None:
        """token: [R] bins of the next position."""
        self.tokens = torch.cat([self.tokens, token[:, None]], dim=1)

    def select(self, rows: torch.Tensor) -> None:
        """Keep (and repeat) rows: rows [R'] indices into the current rows."""
        self.tokens, self.first = self.tokens[rows], self.first[rows]
        if self.starts is not None:
            self.starts = self.starts[rows]
        if self.kv is not None:
            self.kv.select(rows)


class TokenStream:
    """TokenWindow's interface for a banded model: R token sequences streamed one token per model call through
    a sliding cache of the band's latest keys and values; the tokens so far are computed in one forward."""

    def __init__(self, model: TrajectoryTransformer, tokens: torch.Tensor, first: torch.Tensor):
        self.model = model
        self.tokens = tokens  # [R, T] left-padded; position i has column i % D
        self.logits, self.cache = model.prefill(tokens, first)  # [R, N] after the last token fed
        self.fed = tokens.shape[1]  # positions fed to the model

    def next_logits(self) -> torch.Tensor:
        """Logits over the bins of the next position's column.  -> [R, N]"""
        while self.fed < self.tokens.shape[1]:
            self.logits = self.model.stream_logits(self.tokens[:, self.fed], self.fed % self.model.transition_dim,
                                                   self.cache)
            self.fed += 1
        return self.logits.float()

    def append(self, token: torch.Tensor) -> None:
        """token: [R] bins of the next position."""
        self.tokens = torch.cat([self.tokens, token[:, None]], dim=1)

    def select(self, rows: torch.Tensor) -> None:
        """Keep (and repeat) rows: rows [R'] indices into the current rows."""
        self.tokens, self.logits = self.tokens[rows], self.logits[rows]
        self.cache.reorder(rows)


def token_window(model: TrajectoryTransformer, prefix: torch.Tensor, first: torch.Tensor, plan_window: int,
                 use_cache: bool = True) -> TokenWindow | TokenStream:
    """The planner's token sequences: streamed for a banded model with the cache, else a window of at most
    plan_window * D - 1 tokens (cached or not). prefix [R, T], first [R] as in TokenWindow."""
    if use_cache and model.band is not None:
        return TokenStream(model, prefix, first)
    return TokenWindow(model, prefix, first, plan_window * model.transition_dim - 1, use_cache)


def filter_bins(logits: torch.Tensor, k: int = 0, cdf: float = 0.0) -> torch.Tensor:
    """Probabilities [R, N] after dropping the least likely bins that together hold < `cdf` of the mass
    (the most likely bin always stays) and keeping the top `k` (0: all)."""
    probs = logits.softmax(-1)
    if cdf > 0:
        sorted_p, order = probs.sort(dim=-1)  # ascending
        drop = sorted_p.cumsum(-1) < cdf
        probs = probs.masked_fill(torch.zeros_like(drop).scatter(-1, order, drop), 0.0)
    if k:
        kth = probs.topk(min(k, probs.shape[-1]), dim=-1).values[:, -1:]
        probs = probs.masked_fill(probs < kth, 0.0)
    return probs / probs.sum(-1, keepdim=True)


def draw(probs: torch.Tensor, uniforms: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF samples: probs [R, N], uniforms [R] in [0, 1) -> [R] bins."""
    cdf = probs.cumsum(-1)  # the first bin whose cdf exceeds u: a bin of probability 0 is never drawn
    return torch.searchsorted(cdf, (uniforms[:, None] * cdf[:, -1:]).to(cdf.dtype), right=True).squeeze(1).clamp(
        max=probs.shape[-1] - 1)


@torch.no_grad()
def beam_plan(model: TrajectoryTransformer, prefix: torch.Tensor, first: torch.Tensor, settings: TTConfig,
              rngs: list[np.random.Generator], use_cache: bool = True) -> torch.Tensor:
    """Plan for E envs at once.

    prefix: [E, T0] tokens (left-padded) of each env's context transitions followed by its current
    observation; first: [E] position of each env's first real token (a multiple of D); rngs: one
    generator per env (so an env's plan does not depend on the others). Returns the best beam's
    imagined tokens [E, horizon * D - obs_dim] (the last step has no next observation).
    """
    spec = model.spec
    e, w, n, h = len(prefix), settings.beam_width, settings.n_expand, settings.horizon
    device = prefix.device
    centres = model.bin_centres.float()
    win = token_window(model, prefix, first, settings.plan_window, use_cache)
    t0 = prefix.shape[1]
    logits = win.next_logits()  # [E, N], computed once per env, then copied into its beams
    rows = torch.arange(e, device=device).repeat_interleave(w)
    win.select(rows)
    logits = logits[rows]
    rewards = torch.zeros(e * w, h + 1, device=device)
    discounts = settings.discount ** torch.arange(h + 1, device=device, dtype=torch.float32)
    values = torch.zeros(e * w, device=device)

    def sample(logits: torch.Tensor, k: int, cdf: float) -> torch.Tensor:
        if k == 1:
            return logits.argmax(-1)
        per_env = len(logits) // e
        u = torch.from_numpy(np.concatenate([g.random(per_env) for g in rngs])).to(device)
        return draw(filter_bins(logits, k, cdf), u)

    for t in range(h):
        rows = torch.arange(len(logits), device=device).repeat_interleave(n)
        win.select(rows)
        logits, rewards = logits[rows], rewards[rows]
        for _ in range(spec.act_dim):
            win.append(sample(logits, settings.k_act, settings.cdf_act))
            logits = win.next_logits()
        rewards[:, t] = logits.softmax(-1) @ centres[-2]  # expected reward under the model
        win.append(logits.argmax(-1))
        logits = win.next_logits()
        rewards[:, t + 1] = logits.softmax(-1) @ centres[-1]  # expected value after step t
        win.append(logits.argmax(-1))
        values = (rewards * discounts).sum(-1)  # [E * W * n]
        best = values.view(e, w * n).topk(w, dim=1).indices  # [E, W]
        keep = (best + torch.arange(e, device=device)[:, None] * (w * n)).reshape(-1)
        win.select(keep)
        rewards, values = rewards[keep], values[keep]
        if t < h - 1:
            logits = win.next_logits()
            for _ in range(spec.obs_dim):
                win.append(sample(logits, settings.k_obs, 0.0))
                logits = win.next_logits()
    top = values.view(e, w).argmax(1) + torch.arange(e, device=device) * w
    return win.tokens[top, t0:]


class TTPolicy(EpisodeSeeded):
    """Replans every step for every env slot; keeps the last `plan_context` real transitions as context.

    Context transitions carry the reward received and a placeholder value (the top bin; value tokens are
    never attended to). TT maximizes return: the commanded target is not used.
    """

    def __init__(self, model: TrajectoryTransformer, num_envs: int, use_cache: bool = True, seed: int = 0,
                 **planner: Any):
        """planner: PlannerConfig fields overriding the model's saved settings (None: keep the saved one)."""
        super().__init__(seed)
        self.model = model.eval()
        self.settings = planner_settings(model, **planner)
        self.use_cache = use_cache
        spec = model.spec
        self.context: list[list[torch.Tensor]] = [[] for _ in range(num_envs)]  # per slot: [D] token rows
        self.prev_obs = np.zeros((num_envs, spec.obs_dim))
        self.prev_action = np.zeros((num_envs, spec.act_dim))
        self.t = np.zeros(num_envs, dtype=np.int64)

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        super().reset(targets, slots, episodes)
        for slot in slots:
            self.context[int(slot)] = []
            self.t[int(slot)] = 0

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        model, spec, d = self.model, self.model.spec, self.model.transition_dim
        disc = model.discretizer
        o, a = spec.obs_dim, spec.act_dim
        device = model.bin_edges.device
        for i, slot in enumerate(slots):
            slot = int(slot)
            if self.t[slot] > 0:
                step = np.concatenate([self.prev_obs[slot], self.prev_action[slot], [last_reward[i]]])
                tokens = torch.cat([disc.encode(step, slice(0, d - 1)), torch.tensor([model.cfg.num_bins - 1],
                                                                                     device=device)])
                ctx = self.context[slot] + [tokens]
                self.context[slot] = ctx[max(0, len(ctx) - self.settings.plan_context):]
        n_ctx = max(len(self.context[int(s)]) for s in slots)
        obs_tokens = disc.encode(obs, slice(0, o))  # [M, obs_dim]
        prefix = torch.zeros(len(slots), n_ctx * d + o, dtype=torch.int64, device=device)
        first = torch.zeros(len(slots), dtype=torch.int64, device=device)
        for i, slot in enumerate(slots):
            ctx = self.context[int(slot)]
            first[i] = (n_ctx - len(ctx)) * d
            if ctx:
                prefix[i, int(first[i]):n_ctx * d] = torch.cat(ctx)
            prefix[i, n_ctx * d:] = obs_tokens[i]
        plan = beam_plan(model, prefix, first, self.settings, [self.rngs[int(s)] for s in slots], self.use_cache)
        action = disc.decode(plan[:, :a], slice(o, o + a)).cpu().numpy()
        action = np.clip(action, spec.action_low, spec.action_high).astype(np.float32)
        self.prev_obs[slots] = obs
        self.prev_action[slots] = action
        self.t[slots] += 1
        return action
