"""The transformers GPT-2 stack over already-embedded tokens (no word or absolute position embeddings in use)."""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn
from transformers import GPT2Config, GPT2Model
from transformers.utils import logging as hf_logging

from seqrl.errors import SeqrlError


def check_backbone(embed_dim: int, n_head: int, dropout: float) -> None:
    """One-line errors for GPT-2 settings every transformer head shares."""
    if embed_dim < 1 or n_head < 1 or embed_dim % n_head:
        raise SeqrlError(f"--embed-dim ({embed_dim}) must be a positive multiple of --n-head ({n_head})")
    if not 0 <= dropout < 1:
        raise SeqrlError(f"--dropout must be in [0, 1); got {dropout}")


def gpt2_backbone(embed_dim: int, n_layer: int, n_head: int, dropout: float, activation: str,
                  n_positions: int, attn_dropout: Optional[float] = None) -> GPT2Model:
    """GPT-2 blocks as the DT paper and Hugging Face use them (inner size 4x embed).

    DT carries token order in the causal mask and its own timestep embedding: it passes position_ids
    of zeros, so GPT-2's learned position table reduces to one learned bias vector; TT passes real
    positions. attn_dropout defaults to dropout.
    """
    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # vocab_size=1 makes GPT2Config warn about its default bos/eos ids
    try:
        cfg = GPT2Config(vocab_size=1, n_positions=n_positions, n_embd=embed_dim, n_layer=n_layer, n_head=n_head,
                         n_inner=4 * embed_dim, activation_function=activation, resid_pdrop=dropout,
                         embd_pdrop=dropout, attn_pdrop=dropout if attn_dropout is None else attn_dropout,
                         bos_token_id=None, eos_token_id=None, use_cache=False)
        cfg._attn_implementation = "sdpa"
        gpt = GPT2Model(cfg)
        gpt.wte.weight.requires_grad_(False)  # tokens arrive embedded; an unused trainable table breaks DDP
        return gpt
    finally:
        hf_logging.set_verbosity(verbosity)


def run_backbone(gpt: GPT2Model, tokens: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """tokens: [B, L, H] embedded; attention_mask: [B, L] (1 = valid) -> hidden states [B, L, H]."""
    position_ids = torch.zeros(tokens.shape[:2], dtype=torch.long, device=tokens.device)
    return gpt(inputs_embeds=tokens, attention_mask=attention_mask, position_ids=position_ids).last_hidden_state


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
