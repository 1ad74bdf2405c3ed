"""Trajectory Transformer hyperparameters and its planner's settings; importable without torch."""

from __future__ import annotations

from dataclasses import dataclass

from seqrl.config import check_backbone
from seqrl.data.spec import DataNeeds
from seqrl.errors import SeqrlError


@dataclass(frozen=True)
class PlannerConfig:
    """The beam-search planner's settings (the TT paper's gym defaults). Saved with a TT model; every field
    can be overridden at evaluation (`seqrl eval --beam-width ...`)."""

    beam_width: int = 128
    """Planner: beams kept after each imagined step."""
    horizon: int = 15
    """Planner: imagined steps per plan."""
    n_expand: int = 2
    """Planner: action samples per beam and step."""
    plan_context: int = 5
    """Planner: previous real transitions kept as context (0: the current observation only)."""
    plan_window: int = 5
    """Planner: the model sees at most plan_window * D - 1 tokens, cropped by whole transitions (the paper's rule; a
    plan that fits, plan_context + horizon <= plan_window, never moves the window and caches best)."""
    k_obs: int = 1
    """Planner: observation tokens drawn from the top-k bins (1: greedy)."""
    k_act: int = 0
    """Planner: action tokens drawn from the top-k bins (0: no top-k filter)."""
    cdf_act: float = 0.6
    """Planner: drop the least likely action bins that together hold this much probability (0: none)."""

    def __post_init__(self) -> None:
        for name in ("beam_width", "horizon", "n_expand", "plan_window", "k_obs"):
            if getattr(self, name) < 1:
                raise SeqrlError(f"--{name.replace('_', '-')} must be >= 1; got {getattr(self, name)}")
        if self.plan_context < 0 or self.k_act < 0:
            raise SeqrlError(f"--plan-context and --k-act must be >= 0; got {self.plan_context}, {self.k_act}")
        if not 0 <= self.cdf_act < 1:
            raise SeqrlError(f"--cdf-act must lie in [0, 1); got {self.cdf_act}")


@dataclass(frozen=True)
class TTConfig(PlannerConfig):
    """Trajectory Transformer hyperparameters (the paper's gym settings) and its planner's defaults."""

    embed_dim: int = 128
    """Width of the token embeddings and of the transformer."""
    n_layer: int = 4
    """Number of GPT-2 blocks."""
    n_head: int = 4
    """Attention heads per block."""
    dropout: float = 0.1
    """Dropout on embeddings and residuals."""
    attn_dropout: float = 0.1
    """Dropout on attention probabilities (0 lets CPU attention run its fused kernel)."""
    context_len: int = 10
    """Transitions per training sequence (D tokens each)."""
    num_bins: int = 100
    """Bins per column (state, action, reward and value dimensions)."""
    discretization: str = "quantile"
    """Binning: quantile (the paper code's default) or uniform."""
    discount: float = 0.99
    """Discount of the value token."""
    termination_penalty: float = -100.0
    """Added to the reward of a terminating step (0: none; the paper's code replaces that reward by -100)."""
    action_weight: float = 5.0
    """Cross-entropy weight of action tokens."""
    reward_weight: float = 1.0
    """Cross-entropy weight of reward tokens."""
    value_weight: float = 1.0
    """Cross-entropy weight of value tokens."""
    attention_band: int = 0
    """0: every token sees the whole window, with window-relative position embeddings (the paper). N > 0: every
    token sees only the N * D latest tokens, itself included (N tokens of each column, the latest at most one
    transition back), with no position embedding, so a token computes the same wherever the window starts.
    The planner then streams each beam through a key/value cache of those tokens, computing every token once
    however far the plan slides. Needs --plan-window >= n_layer * N + 1 (so the uncached planner's window holds
    a token's whole reach, and both planners compute the same) and --context-len >= --plan-window."""
    recompute_mlp: bool = True
    """Training: recompute each block's MLP activations in the backward pass instead of keeping them (about
    40%% less activation memory for one more [H, 4H] product per block; the same values and gradients)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_backbone(self.embed_dim, self.n_head, self.dropout)
        for name in ("n_layer", "context_len", "num_bins"):
            if getattr(self, name) < 1:
                raise SeqrlError(f"--{name.replace('_', '-')} must be >= 1; got {getattr(self, name)}")
        if self.plan_window > self.context_len:
            raise SeqrlError(f"--plan-window ({self.plan_window}) cannot exceed --context-len ({self.context_len})")
        reach = self.n_layer * self.attention_band + 1  # transitions
        if self.attention_band < 0 or (self.attention_band and self.plan_window < reach):
            raise SeqrlError(f"--attention-band {self.attention_band} needs 0 <= band and --plan-window (so also "
                             f"--context-len) >= n_layer * band + 1 = {reach}; got {self.plan_window}")
        if self.discretization not in ("quantile", "uniform"):
            raise SeqrlError(f"--discretization must be quantile or uniform; got {self.discretization!r}")
        if not 0 <= self.attn_dropout < 1:
            raise SeqrlError(f"--attn-dropout must lie in [0, 1); got {self.attn_dropout}")
        if not 0 < self.discount <= 1:
            raise SeqrlError(f"--discount must lie in (0, 1]; got {self.discount}")
        if min(self.action_weight, self.reward_weight, self.value_weight) < 0:
            raise SeqrlError("the loss weights --action-weight, --reward-weight, --value-weight must be >= 0")

    def data_needs(self) -> DataNeeds:
        """Windows of context_len transitions, with discounted values (the termination penalty included)."""
        return DataNeeds(context_len=self.context_len, discount=self.discount,
                         termination_penalty=self.termination_penalty)
