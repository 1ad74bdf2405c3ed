"""seqrl's Decision Transformer and transformers' `DecisionTransformerModel`: the same architecture, both ways.

The GPT-2 blocks map one to one (gpt.* -> encoder.*), as do the five embeddings and the action head
(predict_action -> predict_action.0). transformers' state and return heads are never used for actions;
its position table is longer, and both models read only its row 0. transformers' model takes normalized
states, returns-to-go already divided by the return scale and actions in [-1, 1] units; its
`action_preds` are seqrl's unit actions (`DecisionTransformer.action_output`).
"""

from __future__ import annotations

from typing import Any

import torch

from seqrl.errors import SeqrlError
from seqrl.models.dt import DecisionTransformer
from seqrl.models.dt_config import DTConfig

EMBEDDINGS = ("embed_timestep", "embed_return", "embed_state", "embed_action", "embed_ln")
HF_POSITIONS = 1024  # transformers' default n_positions; only row 0 is ever read


def check_exportable(model: DecisionTransformer) -> None:
    """One-line errors for the DTs transformers cannot express."""
    if model.spec.is_image:
        raise SeqrlError("transformers' DecisionTransformerModel embeds state vectors with one linear layer; this DT "
                         f"takes images of shape {model.spec.input_shape} through a CNN")
    if model.spec.discrete:
        raise SeqrlError("transformers' DecisionTransformerModel has continuous actions only; this DT is discrete")
    if model.band is not None:
        raise SeqrlError("transformers' DecisionTransformerModel attends to the whole window; this DT was trained "
                         "with --attention-band")


def transformers_config(model: DecisionTransformer) -> Any:
    """The DecisionTransformerConfig of the same architecture."""
    from transformers import DecisionTransformerConfig

    check_exportable(model)
    cfg, spec, gpt = model.cfg, model.spec, model.gpt.config
    return DecisionTransformerConfig(
        state_dim=spec.obs_dim, act_dim=spec.act_dim, hidden_size=cfg.embed_dim, max_ep_len=spec.max_ep_len,
        action_tanh=True, n_layer=cfg.n_layer, n_head=cfg.n_head, n_inner=gpt.n_inner,
        activation_function=cfg.activation, n_positions=max(HF_POSITIONS, gpt.n_positions),
        resid_pdrop=cfg.dropout, embd_pdrop=cfg.dropout, attn_pdrop=cfg.dropout,
        layer_norm_epsilon=gpt.layer_norm_epsilon)


def transformers_state_dict(model: DecisionTransformer, reference: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """seqrl's weights under transformers' names; `reference` (a fresh model's state dict) supplies the unused
    state/return heads and the position rows seqrl does not keep."""
    out = dict(reference)
    for key, value in model.state_dict().items():
        head, _, rest = key.partition(".")
        if head == "gpt":
            name = f"encoder.{rest}"
        elif head == "predict_action":
            name = f"predict_action.0.{rest}"
        elif head in EMBEDDINGS:
            name = key
        else:
            continue
        if name not in out:
            raise SeqrlError(f"no transformers weight for seqrl's {key}")
        if name == "encoder.wpe.weight":
            value = torch.cat([value, out[name][len(value):]])
        if out[name].shape != value.shape:
            raise SeqrlError(f"{key}: seqrl {tuple(value.shape)} vs transformers {tuple(out[name].shape)}")
        out[name] = value.detach().clone()
    return out


# transformers DecisionTransformerConfig settings seqrl's DT does not express, with the value it has
FIXED_SETTINGS = {"action_tanh": True, "layer_norm_epsilon": 1e-5, "scale_attn_weights": True,
                  "scale_attn_by_inverse_layer_idx": False, "reorder_and_upcast_attn": False}


def dt_config_of(hf_config: dict[str, Any], context_len: int, return_scale: float) -> DTConfig:
    """The seqrl DTConfig of a transformers DecisionTransformerConfig (as a dict); settings seqrl cannot
    reproduce exactly are refused by name."""
    for key, value in FIXED_SETTINGS.items():
        if hf_config.get(key, value) != value:
            raise SeqrlError(f"transformers config sets {key}={hf_config[key]!r}; seqrl's DT has {key}={value!r} "
                             "and cannot reproduce this model exactly")
    hidden = int(hf_config["hidden_size"])
    if hf_config.get("n_inner") not in (None, 4 * hidden):
        raise SeqrlError(f"transformers config sets n_inner={hf_config['n_inner']}; seqrl's DT has 4 x hidden_size "
                         f"= {4 * hidden}")
    return DTConfig(embed_dim=hidden, n_layer=int(hf_config["n_layer"]), n_head=int(hf_config["n_head"]),
                    dropout=float(hf_config.get("resid_pdrop", 0.1)), context_len=context_len,
                    return_scale=return_scale, activation=hf_config.get("activation_function", "relu"))


def seqrl_state_dict(hf_state: dict[str, torch.Tensor], model: DecisionTransformer) -> dict[str, torch.Tensor]:
    """transformers' weights under seqrl's names, for `model` (built from dt_config_of); the unused state and
    return heads are dropped and the position table cut to the rows seqrl keeps."""
    out = {}
    for key, reference in model.state_dict().items():
        head, _, rest = key.partition(".")
        name = f"encoder.{rest}" if head == "gpt" else f"predict_action.0.{rest}" if head == "predict_action" else key
        if name not in hf_state:
            raise SeqrlError(f"the transformers checkpoint has no {name} (seqrl's {key})")
        value = hf_state[name]
        if name == "encoder.wpe.weight":
            value = value[: len(reference)]
        if value.shape != reference.shape:
            raise SeqrlError(f"{name}: transformers {tuple(value.shape)} vs seqrl {tuple(reference.shape)}")
        out[key] = value
    return out


def to_transformers(model: DecisionTransformer) -> Any:
    """A transformers DecisionTransformerModel holding this DT's weights (eval mode)."""
    from transformers import DecisionTransformerModel

    hf = DecisionTransformerModel(transformers_config(model))
    hf.load_state_dict(transformers_state_dict(model, hf.state_dict()))
    return hf.eval()
