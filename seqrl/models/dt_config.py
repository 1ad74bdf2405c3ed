"""Decision Transformer hyperparameters: importable without torch, so `seqrl train --help` is instant."""

from __future__ import annotations

from dataclasses import dataclass

from seqrl.config import ENCODERS, check_backbone, check_choice
from seqrl.data.spec import DataNeeds
from seqrl.errors import SeqrlError


@dataclass(frozen=True)
class DTConfig:
    """Decision Transformer hyperparameters (defaults: the DT paper's gym settings)."""

    embed_dim: int = 128
    """Width of every token embedding and of the transformer."""
    n_layer: int = 3
    """Number of GPT-2 blocks."""
    n_head: int = 1
    """Attention heads per block."""
    dropout: float = 0.1
    """Dropout on embeddings, attention and residuals."""
    context_len: int = 20
    """K: timesteps per window (3K tokens)."""
    return_scale: float = 1000.0
    """Returns-to-go are divided by this before embedding."""
    activation: str = "relu"
    """MLP activation inside the GPT-2 blocks."""
    encoder: str = "auto"
    """State embedding: linear (vectors), nature_cnn (uint8 images, the DT paper's Atari encoder), or auto:
    chosen by the data."""
    attention_band: int = 0
    """0: every token sees the whole window (the DT paper). N > 0: every token sees only the 3N-1 latest tokens,
    itself included (at the first layer s_t sees exactly its last N steps); needs --context-len >= n_layer * N, so
    training windows hold a token's whole reach. Evaluation then streams each episode through a key/value cache,
    computing each token once, and gives exactly what the model computes at the end of a full training window."""

    def __post_init__(self) -> None:
        from transformers.activations import ACT2FN  # validation only: the import is slow

        check_backbone(self.embed_dim, self.n_head, self.dropout)
        if self.n_layer < 1 or self.context_len < 1:
            raise SeqrlError("--n-layer and --context-len must be >= 1")
        if self.return_scale <= 0:
            raise SeqrlError(f"--return-scale must be > 0; got {self.return_scale}")
        if self.attention_band < 0 or self.attention_band * self.n_layer > self.context_len:
            raise SeqrlError(f"--attention-band {self.attention_band} needs 0 <= band and --context-len >= "
                             f"n_layer * band = {self.n_layer * max(self.attention_band, 0)}; got {self.context_len}")
        check_choice(self.encoder, ENCODERS, "--encoder")
        if self.activation not in ACT2FN:
            raise SeqrlError(f"--activation {self.activation!r} unknown; e.g. relu, gelu, gelu_new, silu")

    def data_needs(self) -> DataNeeds:
        return DataNeeds(context_len=self.context_len)
