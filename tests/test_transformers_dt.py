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


def test_a_transformers_checkpoint_evaluates_in_seqrl_with_its_actions(synthetic, tmp_path):
    """transformers -> seqrl: a directory saved by DecisionTransformerModel.save_pretrained loads through
    from_pretrained (the statistics it lacks from a dataset) and acts as transformers does."""
    from transformers import DecisionTransformerConfig, DecisionTransformerModel

    from seqrl.hub import from_pretrained

    torch.manual_seed(1)
    hf = DecisionTransformerModel(DecisionTransformerConfig(state_dim=3, act_dim=2, hidden_size=16, n_layer=2,
                                                            n_head=2, max_ep_len=50, activation_function="gelu_new"))
    for p in hf.parameters():
        p.data.normal_(0, 0.3)
    hf.save_pretrained(tmp_path / "hf")
    synthetic.save(tmp_path / "data")
    with pytest.raises(SeqrlError, match="pass --return-scale, --context-len, --dataset"):
        from_pretrained(str(tmp_path / "hf"))
    model = from_pretrained(str(tmp_path / "hf"), dataset=str(tmp_path / "data"), return_scale=10.0, context_len=4)
    batch = FlatEpisodes(synthetic).windows(torch.arange(0, 36, 3), 4)
    with torch.no_grad():
        ours = model.action_output(model.hidden_states(batch.observations, batch.actions, batch.returns_to_go,
                                                       batch.timesteps, batch.attention_mask))
        theirs = hf.eval()(**hf_inputs(model, batch)).action_preds
    valid = batch.attention_mask.bool()
    assert (ours[valid] - theirs[valid]).abs().max() <= 1e-6


def test_export_writes_a_directory_transformers_loads(synthetic, tmp_path):
    """seqrl -> transformers: `seqrl export hf` output loads in transformers with equal actions, and back in seqrl."""
    from transformers import DecisionTransformerModel

    from seqrl.cli import main
    from seqrl.hub import from_pretrained, save_pretrained

    torch.manual_seed(2)
    spec = dataclasses.replace(DataSpec.from_episodes(synthetic, "t"), action_low=[-2.0, 0.0], action_high=[2.0, 1.0])
    model = DecisionTransformer(dataclasses.replace(TINY_DT, n_layer=2), spec).eval()
    for p in model.parameters():
        p.data.normal_(0, 0.3)
    save_pretrained(model, tmp_path / "dt")
    assert main(["export", "hf", str(tmp_path / "dt"), str(tmp_path / "hf")]) == 0
    hf = DecisionTransformerModel.from_pretrained(tmp_path / "hf").eval()
    again = from_pretrained(str(tmp_path / "hf"))  # seqrl_normalization.json supplies the rest
    batch = FlatEpisodes(synthetic).windows(torch.arange(0, 36, 3), TINY_DT.context_len)
    valid = batch.attention_mask.bool()
    with torch.no_grad():
        ours = model.action_output(model.hidden_states(batch.observations, batch.actions, batch.returns_to_go,
                                                       batch.timesteps, batch.attention_mask))
        theirs = hf(**hf_inputs(model, batch)).action_preds
        back = again.action_output(again.hidden_states(batch.observations, batch.actions, batch.returns_to_go,
                                                       batch.timesteps, batch.attention_mask))
    assert (ours[valid] - theirs[valid]).abs().max() <= 1e-6
    assert torch.equal(ours, back) and again.spec.action_low == [-2.0, 0.0]


@pytest.mark.parametrize("setting, message", [({"action_tanh": False}, "action_tanh=False"),
                                              ({"n_inner": 40}, "n_inner=40"),
                                              ({"layer_norm_epsilon": 1e-6}, "layer_norm_epsilon")])
def test_transformers_configs_seqrl_cannot_reproduce_are_refused(synthetic, tmp_path, setting, message):
    from transformers import DecisionTransformerConfig, DecisionTransformerModel

    from seqrl.hub import from_pretrained

    DecisionTransformerModel(DecisionTransformerConfig(state_dim=3, act_dim=2, hidden_size=16, n_layer=1,
                                                       **setting)).save_pretrained(tmp_path / "hf")
    synthetic.save(tmp_path / "data")
    with pytest.raises(SeqrlError, match=message):
        from_pretrained(str(tmp_path / "hf"), dataset=str(tmp_path / "data"), return_scale=1.0, context_len=4)
