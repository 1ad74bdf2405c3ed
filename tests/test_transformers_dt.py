"""seqrl's DT and transformers' DecisionTransformerModel on the same weights give the same actions."""

import dataclasses

import pytest
import torch
from conftest import TINY_DT

from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes
from seqrl.errors import SeqrlError
from seqrl.models.dt import DecisionTransformer
from seqrl.models.transformers_dt import to_transformers


def hf_inputs(model: DecisionTransformer, batch) -> dict:
    """A seqrl batch as transformers' DT takes it: normalized states, scaled returns, unit actions."""
    states = (batch.observations - model.state_mean) / model.state_std
    return {"states": states, "actions": model.units.to_unit(batch.actions), "rewards": batch.rewards[..., None],
            "returns_to_go": (batch.returns_to_go / model.cfg.return_scale)[..., None],
            "timesteps": batch.timesteps, "attention_mask": batch.attention_mask}


@pytest.mark.parametrize("activation", ["relu", "gelu_new"])
def test_same_actions_as_transformers(synthetic, activation):
    torch.manual_seed(0)
    spec = dataclasses.replace(DataSpec.from_episodes(synthetic, "t"), action_low=[-2.0, 0.0], action_high=[2.0, 1.0])
    cfg = dataclasses.replace(TINY_DT, n_layer=2, n_head=2, activation=activation)
    model = DecisionTransformer(cfg, spec).eval()
    for p in model.parameters():  # GPT-2's init leaves LayerNorms at 1/0 and biases at 0: make every weight count
        p.data.normal_(0, 0.3)
    hf = to_transformers(model)
    batch = FlatEpisodes(synthetic).windows(torch.arange(0, 36, 3), cfg.context_len)  # some left-padded
    with torch.no_grad():
        ours = model.action_output(model.hidden_states(batch.observations, batch.actions, batch.returns_to_go,
                                                       batch.timesteps, batch.attention_mask))
        theirs = hf(**hf_inputs(model, batch)).action_preds
    valid = batch.attention_mask.bool()
    assert (~valid).any()  # the check covers padding
    assert (ours[valid] - theirs[valid]).abs().max() <= 1e-6


def test_banded_and_discrete_dts_are_refused(synthetic):
    spec = DataSpec.from_episodes(synthetic, "t")
    banded = DecisionTransformer(dataclasses.replace(TINY_DT, attention_band=2), spec)
    with pytest.raises(SeqrlError, match="attention-band"):
        to_transformers(banded)
    discrete = dataclasses.replace(spec, discrete=True, num_actions=3, act_dim=1)
    with pytest.raises(SeqrlError, match="discrete"):
        to_transformers(DecisionTransformer(TINY_DT, discrete))
