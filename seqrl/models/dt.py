"""Decision Transformer (Chen et al., 2021): interleaved (R_t, s_t, a_t) tokens, action read from s_t's token."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from seqrl.data.spec import DataSpec
from seqrl.data.windows import Batch
from seqrl.errors import SeqrlError
from seqrl.models.actions import UnitActions
from seqrl.models.backbone import (
    SlidingCache,
    causal_mask,
    gpt2_backbone,
    gpt2_forward,
    gpt2_init,
    gpt2_stream,
)
from seqrl.models.base import HeadModel, HeadOutput
from seqrl.models.dt_config import DTConfig
from seqrl.models.encoders import state_encoder


class DecisionTransformer(HeadModel):
    """The DT head. Takes raw observations/returns/actions; normalization lives in its buffers."""

    def __init__(self, cfg: DTConfig, spec: DataSpec):
        super().__init__(cfg, spec)
        h = cfg.embed_dim
        mean, std = spec.mean_std()
        self.register_buffer("state_mean", torch.from_numpy(mean), persistent=False)
        self.register_buffer("state_std", torch.from_numpy(std), persistent=False)
        if spec.discrete:
            self.embed_action = nn.Embedding(spec.num_actions, h)
            self.predict_action = nn.Linear(h, spec.num_actions)
        else:
            self.embed_action = nn.Linear(spec.act_dim, h)
            self.predict_action = nn.Linear(h, spec.act_dim)
            self.units = UnitActions(spec)
        self.embed_return = nn.Linear(1, h)
        self.embed_state = state_encoder(cfg.encoder, spec, h)  # nn.Linear, or the CNN for images
        self.embed_timestep = nn.Embedding(spec.max_ep_len, h)
        self.embed_ln = nn.LayerNorm(h)
        for layer in (self.embed_action, self.predict_action, self.embed_return, self.embed_state,
                      self.embed_timestep, self.embed_ln):
            gpt2_init(layer)
        self.gpt = gpt2_backbone(h, cfg.n_layer, cfg.n_head, cfg.dropout, cfg.activation, 3 * cfg.context_len)

    # ---------------------------------------------------------------- model

    @property
    def band(self) -> Optional[int]:
        """Tokens each token sees (attention_band's 3N - 1), or None: the whole window."""
        return 3 * self.cfg.attention_band - 1 if self.cfg.attention_band else None

    def tokens(
        self,
        observations: torch.Tensor,  # [B, K, *input_shape] raw
        actions: torch.Tensor,  # [B, K, act_dim] raw (or [B, K] int64)
        returns_to_go: torch.Tensor,  # [B, K] raw
        timesteps: torch.Tensor,  # [B, K] int64
        states_embedded: bool = False,
    ) -> torch.Tensor:
        """Embedded tokens R_1, s_1, a_1, R_2, ... with GPT-2's position bias.  -> [B, 3K, H]
        states_embedded: `observations` are already embed_state's output [B, K, H] (a policy's cache)."""
        b, k = timesteps.shape
        r, s, a = self._embedded(observations, actions, returns_to_go, states_embedded)  # each [B, K, H]
        time = self.embed_timestep(timesteps.clamp(0, self.spec.max_ep_len - 1))
        tokens = torch.stack([r + time, s + time, a + time], dim=2)  # [B, K, 3, H]
        # order lives in the mask and the timestep embedding: every token takes GPT-2's position 0 (a bias)
        return self.embed_ln(tokens.reshape(b, 3 * k, -1)) + self.gpt.wpe.weight[0]

    def step_tokens(
        self,
        prev_actions: torch.Tensor,  # [M, act_dim] raw (or [M] int64): a_{t-1}
        observations: torch.Tensor,  # [M, *input_shape] raw: s_t
        returns_to_go: torch.Tensor,  # [M] raw: R_t
        timesteps: torch.Tensor,  # [M] int64: t
    ) -> torch.Tensor:
        """The tokens a_{t-1}, R_t, s_t exactly as tokens() embeds them in a window.  -> [M, 3, H]"""
        r, s, a = self._embedded(observations, prev_actions, returns_to_go)  # each [M, H]
        time = self.embed_timestep(torch.stack([timesteps - 1, timesteps], 1).clamp(0, self.spec.max_ep_len - 1))
        tokens = torch.stack([a + time[:, 0], r + time[:, 1], s + time[:, 1]], dim=1)
        return self.embed_ln(tokens) + self.gpt.wpe.weight[0]

    def _embedded(self, observations: torch.Tensor, actions: torch.Tensor, returns_to_go: torch.Tensor,
                  states_embedded: bool = False) -> tuple[torch.Tensor, ...]:
        """Return, state and action embeddings before the timestep: [..., H] each for inputs [..., dim]."""
        s = observations if states_embedded else self.embed_states(observations)
        r = self.embed_return((returns_to_go / self.cfg.return_scale).unsqueeze(-1))
        a = self.embed_action(actions) if self.spec.discrete else self.embed_action(self.units.to_unit(actions))
        return r, s, a

    def embed_states(self, observations: torch.Tensor) -> torch.Tensor:
        """State embeddings [..., H] of raw observations [..., *input_shape] (vectors normalized first)."""
        if self.spec.is_image:
            return self.embed_state(observations)
        return self.embed_state((observations - self.state_mean) / self.state_std)

    def hidden_states(
        self,
        observations: torch.Tensor,  # [B, K, *input_shape] raw
        actions: torch.Tensor,  # [B, K, act_dim] raw (or [B, K] int64)
        returns_to_go: torch.Tensor,  # [B, K] raw
        timesteps: torch.Tensor,  # [B, K] int64
        attention_mask: torch.Tensor,  # [B, K] 1 = valid
        last_only: bool = False,
        band: Optional[int] = None,
        states_embedded: bool = False,
    ) -> torch.Tensor:
        """Output at each state token, the one that predicts a_t.  -> [B, K, H] (or [B, 1, H]: last_only)

        band: each token sees at most this many tokens back (causal_mask); default: the model's own (self.band).
        states_embedded: observations are embed_states() of each step [B, K, H] (a policy's cache).
        """
        k = attention_mask.shape[1]
        tokens = self.tokens(observations, actions, returns_to_go, timesteps, states_embedded)  # [B, 3K, H]
        allowed = causal_mask(attention_mask.repeat_interleave(3, dim=1), self.band if band is None else band)
        states = torch.arange(3 * k - 2 if last_only else 1, 3 * k, 3, device=tokens.device)  # s_t tokens
        return gpt2_forward(self.gpt, tokens, allowed, queries=states)

    def action_output(self, hidden: torch.Tensor) -> torch.Tensor:
        """[B, K, H] -> unit actions [B, K, act_dim] (tanh) or logits [B, K, num_actions]."""
        out = self.predict_action(hidden)
        return out if self.spec.discrete else torch.tanh(out)

    def env_action(self, hidden: torch.Tensor) -> torch.Tensor:
        """[..., H] -> the action to take: raw continuous [..., act_dim] or greedy ints [...]."""
        out = self.action_output(hidden)
        return out.argmax(-1) if self.spec.discrete else self.units.from_unit(out)

    def forward(self, batch: Batch) -> HeadOutput:
        """Masked action loss over the valid steps of the windows (MSE in unit space, or cross-entropy)."""
        pred = self.action_output(self.hidden_states(batch.observations, batch.actions, batch.returns_to_go,
                                                     batch.timesteps, batch.attention_mask))
        valid = batch.attention_mask.bool()
        if self.spec.discrete:
            loss = F.cross_entropy(pred[valid].float(), batch.actions[valid])
            error = (pred[valid].argmax(-1) != batch.actions[valid]).float().mean()
            return HeadOutput(loss=loss, metrics={"action_error": error})
        loss = F.mse_loss(pred[valid].float(), self.units.to_unit(batch.actions)[valid])
        return HeadOutput(loss=loss, metrics={"action_mse": loss.detach()})

    @torch.no_grad()
    def act(
        self,
        observations: torch.Tensor,  # [B, K, *input_shape]
        actions: torch.Tensor,  # [B, K, act_dim] (slot K-1 unused) or [B, K]
        returns_to_go: torch.Tensor,  # [B, K]
        timesteps: torch.Tensor,  # [B, K]
        attention_mask: torch.Tensor,  # [B, K], the last step valid
        states_embedded: bool = False,
    ) -> torch.Tensor:
        """Action for the last step of each window: raw continuous [B, act_dim] or ints [B] (greedy).
        states_embedded: observations are embed_states() of each step [B, K, H], kept by the policy."""
        return self.env_action(self.hidden_states(observations, actions, returns_to_go, timesteps, attention_mask,
                                                  last_only=True, states_embedded=states_embedded)[:, -1])

    @torch.no_grad()
    def act_streaming(
        self,
        cache: SlidingCache,  # from new_cache(); updated in place
        rows: Optional[np.ndarray],  # [M] int64 cache rows (None: all, in order)
        prev_actions: torch.Tensor,  # [M, act_dim] raw (or [M] int64): the previous step's action
        observations: torch.Tensor,  # [M, *input_shape] raw
        returns_to_go: torch.Tensor,  # [M] raw
        timesteps: torch.Tensor,  # [M] int64
        first: torch.Tensor,  # [M] bool: an episode's first step (no previous action)
    ) -> torch.Tensor:
        """act() for a banded model, streamed: feeds a_{t-1}, R_t, s_t through the cache.  -> [M, act_dim] or [M]"""
        new = self.step_tokens(prev_actions, observations, returns_to_go, timesteps)  # [M, 3, H]
        valid = torch.stack([~first, torch.ones_like(first), torch.ones_like(first)], 1)  # [M, 3]
        return self.env_action(gpt2_stream(self.gpt, new, valid, cache, rows))

    def new_cache(self, batch: int) -> SlidingCache:
        """Key/value memory for streaming `batch` episodes through a banded model (act_streaming)."""
        if self.band is None:
            raise SeqrlError("streaming needs a model trained with --attention-band")
        return SlidingCache(self.gpt, batch, self.band, 3)
