"""RvS (Emmons et al., 2022) and behaviour cloning: one MLP policy pi(a | s, w).

w is the average reward-to-go (RvS-R), a hindsight goal (RvS-G) or nothing (BC; %BC is BC on the
top episodes, chosen by the trainer's --top-percent). Continuous actions: Gaussian with a
state-independent log-std trained by NLL, the mean (tanh, in [-1, 1] units) used at evaluation.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from seqrl.data.spec import DataSpec
from seqrl.data.targets import average_reward_to_go
from seqrl.data.windows import Batch
from seqrl.errors import SeqrlError
from seqrl.models.actions import UnitActions
from seqrl.models.base import HeadModel, HeadOutput
from seqrl.models.encoders import NatureCNN, encoder_kind
from seqrl.models.rvs_config import RvSConfig

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # clamp of the Gaussian's learned log-std in the NLL


class RvSModel(HeadModel):
    """MLP policy: normalized observation and outcome in, mean unit action (or logits) out."""

    def __init__(self, cfg: RvSConfig, spec: DataSpec):
        super().__init__(cfg, spec)
        mean, std = spec.mean_std()
        self.register_buffer("state_mean", torch.from_numpy(mean), persistent=False)
        self.register_buffer("state_std", torch.from_numpy(std), persistent=False)
        # images go through the CNN to hidden_dim features; vectors enter the MLP normalized
        self.encoder = NatureCNN(spec.input_shape, cfg.hidden_dim, output="relu") if encoder_kind(
            cfg.encoder, spec) == "nature_cnn" else None
        if spec.is_image and cfg.conditioning == "goal" and not spec.goal_dim:
            raise SeqrlError("rvs-g on image observations needs the env's goal vectors (achieved_goal / "
                             "desired_goal in the data); an image is not a goal")
        # goals: the env's goal vector where the data has one, else a slice of a vector observation
        full = spec.goal_dim or (0 if spec.is_image else spec.obs_dim)
        dims = list(cfg.goal_dims) or list(range(full))
        if any(d < 0 or d >= full for d in dims):
            raise SeqrlError(f"--goal-dims {cfg.goal_dims} out of range for a goal of {full} values")
        self.register_buffer("goal_index", torch.tensor(dims, dtype=torch.long), persistent=False)
        gm, gs = (spec.goal_mean, spec.goal_std) if spec.goal_dim else (spec.state_mean, spec.state_std)
        self.register_buffer("goal_mean", torch.tensor(gm, dtype=torch.float32)[self.goal_index], persistent=False)
        self.register_buffer("goal_std", torch.tensor(gs, dtype=torch.float32)[self.goal_index], persistent=False)
        cond_dim = {"reward": 1, "goal": len(dims), "none": 0}[cfg.conditioning]
        layers: list[nn.Module] = []
        width = (cfg.hidden_dim if self.encoder is not None else spec.obs_dim) + cond_dim
        for _ in range(cfg.n_layers):
            layers += [nn.Linear(width, cfg.hidden_dim), nn.ReLU(), nn.Dropout(cfg.dropout)]
            width = cfg.hidden_dim
        self.trunk = nn.Sequential(*layers)
        out_dim = spec.num_actions if spec.discrete else spec.act_dim
        self.head = nn.Linear(width, out_dim)
        if not spec.discrete:
            self.log_std = nn.Parameter(torch.zeros(spec.act_dim))
            self.units = UnitActions(spec)

    def condition(self, outcome: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        """Raw outcome -> network input: [B] average reward-to-go, or a goal [B, goal_dim] (the full goal
        vector, or already the selected dimensions)."""
        if self.cfg.conditioning == "reward":
            return (outcome / self.spec.reward_scale).unsqueeze(-1).float()
        if self.cfg.conditioning == "goal":
            g = outcome if outcome.shape[-1] == len(self.goal_index) else outcome[:, self.goal_index]
            return (g - self.goal_mean) / self.goal_std
        return None

    def logits(self, observations: torch.Tensor, outcome: Optional[torch.Tensor]) -> torch.Tensor:
        """observations [B, *input_shape] raw; outcome as in `condition` -> mean unit action [B, act_dim] or logits."""
        if self.encoder is not None:
            x = self.encoder(observations)
        else:
            x = (observations - self.state_mean) / self.state_std
        c = self.condition(outcome)
        if c is not None:
            x = torch.cat([x, c], dim=-1)
        out = self.head(self.trunk(x))
        return out if self.spec.discrete else torch.tanh(out)

    def outcome_of(self, batch: Batch) -> Optional[torch.Tensor]:
        """The outcome each window's last step is conditioned on: [B] average reward-to-go, [B, goal_dim] or None."""
        if self.cfg.conditioning == "reward":
            return average_reward_to_go(batch.returns_to_go[:, -1], batch.timesteps[:, -1], self.spec.longest_episode)
        if self.cfg.conditioning == "goal":
            if batch.goals is None:
                raise SeqrlError("RvS-G needs hindsight goals in the batch")
            return batch.goals
        return None

    def forward(self, batch: Batch) -> HeadOutput:
        out = self.logits(batch.observations[:, -1], self.outcome_of(batch))
        if self.spec.discrete:
            loss = F.cross_entropy(out.float(), batch.actions[:, -1])
            error = (out.argmax(-1) != batch.actions[:, -1]).float().mean()
            return HeadOutput(loss=loss, metrics={"action_error": error})
        target = self.units.to_unit(batch.actions[:, -1])
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        nll = (0.5 * ((target - out.float()) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)
        mse = F.mse_loss(out.float().detach(), target)
        return HeadOutput(loss=nll.mean(), metrics={"action_mse": mse})

    @torch.no_grad()
    def act(self, observations: torch.Tensor, outcome: Optional[torch.Tensor]) -> torch.Tensor:
        """Deterministic action: the Gaussian mean in env units [B, act_dim], or the argmax [B]."""
        out = self.logits(observations, outcome)
        return out.argmax(-1) if self.spec.discrete else self.units.from_unit(out)
