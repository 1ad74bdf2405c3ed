"""Decision Transformer (Chen et al., 2021): interleaved (R_t, s_t, a_t) tokens, action read from s_t's token."""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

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
    layer_norm_args,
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
        stream: "DTStream",  # from new_stream(); its cache is updated in place, its first M rows streamed
        prev_actions: torch.Tensor,  # [M, act_dim] raw (or [M] int64): the previous step's action
        observations: torch.Tensor,  # [M, *input_shape] raw
        returns_to_go: torch.Tensor,  # [M] raw
        timesteps: torch.Tensor,  # [M] int64
        first: torch.Tensor,  # [M] bool: an episode's first step (no previous action)
    ) -> torch.Tensor:
        """act() for a banded model, streamed: feeds a_{t-1}, R_t, s_t through the cache.  -> [M, act_dim] or [M]"""
        new = stream.tokens(prev_actions, observations, returns_to_go, timesteps)  # [M, 3, H]
        valid = torch.ones(new.shape[:2], dtype=torch.bool, device=new.device)  # [M, 3]
        valid[:, 0] = ~first
        return stream.actions(gpt2_stream(new, valid, stream.cache))

    def new_stream(self, batch: int) -> "DTStream":
        """The state for streaming `batch` episodes through a banded model (act_streaming), made from the
        weights as they are now."""
        if self.band is None:
            raise SeqrlError("streaming needs a model trained with --attention-band")
        cache = SlidingCache(self.gpt, batch, self.band, 3)
        if isinstance(self.embed_state, nn.Linear) and not self.spec.discrete:
            folded = FoldedEnds(self)
            return DTStream(cache, folded.tokens, folded.actions)
        return DTStream(cache, self.step_tokens, self.env_action)


class FoldedEnds:
    """A stream's two ends for vector observations and continuous actions, each folded into a few operations:
    step_tokens() (one product, one table row and one LayerNorm) and env_action() (one product, tanh and one
    multiply-add).

    Everything before the embedding LayerNorm is affine in (a_{t-1}, R_t, s_t): the action's unit mapping,
    the return scale, the state normalization and the three embeddings fold into one [act_dim + 1 + obs_dim,
    3H] map, and the timestep embeddings of (t - 1, t, t) with the map's bias into a [max_ep_len + 1, 3H]
    table (row t; the last row serves every later t, as step_tokens' clamp does). GPT-2's position bias joins
    the LayerNorm's bias; from_unit after the tanh is one multiply-add. Equal to the unfolded methods up to
    float rounding (tested), except that to_unit's clip is not applied to a previous action outside the
    bounds: a stream feeds back its own actions, which lie within them. Copies the weights: a snapshot of
    the model when it is made.
    """

    def __init__(self, model: DecisionTransformer):
        h, spec = model.cfg.embed_dim, model.spec
        act_dim, obs_dim, max_len = spec.act_dim, spec.obs_dim, spec.max_ep_len
        units = model.units
        with torch.no_grad():
            wa, ws = model.embed_action.weight, model.embed_state.weight / model.state_std  # [H, act_dim], [H, obs_dim]
            if units.bounded:  # to_unit(a) = a * a_scale + a_shift; from_unit(u) = u * half + centre
                a_scale = 2 / (units.high - units.low)
                a_shift = -units.low * a_scale - 1
                self.half = (units.high - units.low) / 2
                self.centre = units.low + self.half
            else:
                a_scale = torch.ones(act_dim, dtype=wa.dtype, device=wa.device)
                a_shift = torch.zeros_like(a_scale)
                self.half, self.centre = a_scale, a_shift
            weight = torch.zeros(act_dim + 1 + obs_dim, 3 * h, dtype=wa.dtype, device=wa.device)
            weight[:act_dim, :h] = (wa * a_scale).T
            weight[act_dim, h:2 * h] = model.embed_return.weight[:, 0] / model.cfg.return_scale
            weight[act_dim + 1:, 2 * h:] = ws.T
            bias = torch.cat([model.embed_action.bias + wa @ a_shift, model.embed_return.bias,
                              model.embed_state.bias - ws @ model.state_mean])
            time = model.embed_timestep.weight  # [max_ep_len, H]
            t = torch.arange(max_len + 1, device=time.device)
            now = time[t.clamp(max=max_len - 1)]
            self.table = torch.cat([time[(t - 1).clamp(0, max_len - 1)], now, now], 1) + bias  # [max_ep_len + 1, 3H]
            self.weight = weight  # [act_dim + 1 + obs_dim, 3H]
            shape, ln_weight, ln_bias, eps = layer_norm_args(model.embed_ln)
            self.ln = shape, ln_weight.clone(), ln_bias + model.gpt.wpe.weight[0], eps
            self.out_weight = model.predict_action.weight.T.clone()  # [H, act_dim]
            self.out_bias = model.predict_action.bias.clone()
        self.last = max_len

    def tokens(
        self,
        prev_actions: torch.Tensor,  # [M, act_dim] raw: a_{t-1}
        observations: torch.Tensor,  # [M, obs_dim] raw: s_t
        returns_to_go: torch.Tensor,  # [M] raw: R_t
        timesteps: torch.Tensor,  # [M] int64: t
    ) -> torch.Tensor:
        """step_tokens(): the tokens a_{t-1}, R_t, s_t.  -> [M, 3, H]"""
        inputs = torch.cat([prev_actions, returns_to_go[:, None], observations], 1)
        x = torch.addmm(self.table[timesteps.clamp(max=self.last)], inputs, self.weight)
        return F.layer_norm(x.view(len(x), 3, -1), *self.ln)

    def actions(self, hidden: torch.Tensor) -> torch.Tensor:
        """env_action(): hidden [M, H] -> raw actions [M, act_dim]."""
        return torch.addcmul(self.centre, torch.addmm(self.out_bias, hidden, self.out_weight).tanh_(), self.half)


class DTStream(NamedTuple):
    """A banded DT's rollout state: the key/value cache and the two ends that feed it and read it."""

    cache: SlidingCache
    tokens: Callable[..., torch.Tensor]  # step_tokens(), or FoldedEnds.tokens
    actions: Callable[[torch.Tensor], torch.Tensor]  # env_action(), or FoldedEnds.actions
