"""One tester over every registered head: trains through fit(), loss falls, save/load gives the same actions."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from seqrl.config import TrainConfig
from seqrl.data.spec import DataNeeds, DataSpec
from seqrl.data.targets import average_reward_to_go, hindsight_goal_indices, top_percent_episodes
from seqrl.data.windows import Batch, FlatEpisodes, WindowSampler
from seqrl.heads import HEADS, Head, algo_of, make_policy, model_config
from seqrl.hub import from_pretrained
from seqrl.models.actions import UnitActions
from seqrl.models.base import HeadModel, HeadOutput
from seqrl.policies.rvs import RvSPolicy
from seqrl.training.trainer import fit

SMALL = {"dt": dict(embed_dim=16, n_layer=1, context_len=4), "rvs-r": dict(hidden_dim=32),
         "rvs-g": dict(hidden_dim=32, goal_dims=[0, 2]), "bc": dict(hidden_dim=32),
         "tt": dict(embed_dim=16, n_layer=1, n_head=2, context_len=3, plan_context=2, plan_window=2, num_bins=8,
                    beam_width=4,
                    horizon=2)}


@pytest.mark.parametrize("algo", sorted(SMALL))
def test_every_head_trains_saves_and_loads(algo, synthetic, tmp_path):
    assert set(SMALL) == set(HEADS), "add the new head to SMALL"
    cfg = TrainConfig(dataset="synthetic", out=str(tmp_path / algo), algo=algo, steps=40, batch_size=32,
                      warmup_steps=0, lr=3e-3, log_every=10, checkpoint_every=40, weight_decay=0.0)
    fit(cfg, model_config(algo, **SMALL[algo]), synthetic)
    losses = [line for line in (tmp_path / algo / "metrics.jsonl").read_text().splitlines()]
    first, last = (float(__import__("json").loads(x)["loss"]) for x in (losses[0], losses[-1]))
    assert last < first, f"{algo}: loss {first} -> {last}"
    assert all(0 <= __import__("json").loads(x)["action_mse"] <= 4 for x in losses)  # every head's action error
    model = from_pretrained(str(tmp_path / algo))
    assert algo_of(model) == algo
    again = from_pretrained(str(tmp_path / algo))
    opts = {"goal": [0.5, -0.5]} if algo == "rvs-g" else {}
    p1, p2 = make_policy(model, 3, **opts), make_policy(again, 3, **opts)
    slots = np.arange(3)
    p1.reset(np.array([5.0, 1.0, -2.0]), slots)
    p2.reset(np.array([5.0, 1.0, -2.0]), slots)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, r = rng.normal(size=(3, 3)).astype(np.float32), rng.normal(size=3)
        a1, a2 = p1.act(obs, r, slots), p2.act(obs, r, slots)
        np.testing.assert_array_equal(a1, a2)
        assert a1.shape == (3, 2) and np.abs(a1).max() <= 1.0


def test_average_reward_to_go_hand_computed():
    rtg = np.array([100.0, 60.0, 30.0, 5.0])
    t = np.array([0, 1, 8, 12])
    np.testing.assert_allclose(average_reward_to_go(rtg, t, horizon=10), [10.0, 60.0 / 9, 15.0, 5.0])
    torch.testing.assert_close(average_reward_to_go(torch.tensor(rtg), torch.tensor(t), 10),
                               torch.tensor([10.0, 60.0 / 9, 15.0, 5.0], dtype=torch.float64))


def test_rvs_policy_decrements_or_holds_the_target(synthetic):
    spec = DataSpec.from_episodes(synthetic, "t")  # longest episode: 12 steps = H
    from seqrl.models.rvs import RvSModel

    model = RvSModel(model_config("rvs-r", hidden_dim=8), spec)
    seen = []
    model.act = lambda obs, outcome: (seen.append(outcome.clone()), torch.zeros(len(obs), 2))[1]
    for hold, expected in [(False, [24 / 12, 20 / 11, 17 / 10]), (True, [24 / 12] * 3)]:
        seen.clear()
        p = RvSPolicy(model, 1, hold_target=hold)
        p.reset(np.array([24.0]), np.array([0]))
        for r in (99.0, 4.0, 3.0):  # the first reward is the episode start's and ignored
            p.act(np.zeros((1, 3), np.float32), np.array([r]), np.array([0]))
        np.testing.assert_allclose([float(x) for x in seen], expected, rtol=1e-6)


def test_hindsight_goals_never_look_into_the_past(synthetic):
    idx = np.array([0, 3, 4, 5, 20])
    end = np.array([5, 5, 5, 14, 21])
    for u in (np.zeros(5), np.full(5, 0.999999), np.array([0.5, 0.5, 0.5, 0.5, 0.5])):
        g = hindsight_goal_indices(idx, end, u)
        assert (g >= idx).all() and (g < end).all()
    np.testing.assert_array_equal(hindsight_goal_indices(idx, end, np.full(5, 0.5)), [2, 4, 4, 9, 20])
    flat = FlatEpisodes(synthetic)
    s = WindowSampler(flat, 1, 4096, seed=0, hindsight_goals=True)
    b = s.sample()
    # each goal is an observation from the same episode at or after the sampled step
    goal_idx = (b.goals[:, None, :] == flat.observations[None]).all(-1).int().argmax(-1)
    last = (b.observations[:, -1][:, None, :] == flat.observations[None]).all(-1).int().argmax(-1)
    assert (goal_idx >= last).all() and (goal_idx < flat.episode_end[last]).all()


def test_top_percent_episodes():
    returns = np.array([5.0, 1.0, 9.0, 3.0, 7.0, 0.0, 2.0, 8.0, 4.0, 6.0])
    assert top_percent_episodes(returns, 10).tolist() == [2]
    assert top_percent_episodes(returns, 25).tolist() == [2, 4, 7]
    assert top_percent_episodes(returns, 100).tolist() == list(range(10))
    assert top_percent_episodes(returns, 1).tolist() == [2]


def test_filtered_bc_samples_only_top_episodes(synthetic, tmp_path):
    from seqrl.training.trainer import top_percent_weights

    w = top_percent_weights(synthetic, 20)  # 1 of 5 episodes
    best = int(np.argmax(synthetic.returns))
    flat = FlatEpisodes(synthetic)
    sampler = WindowSampler(flat, 1, 500, seed=0, weights=w)
    b = sampler.sample()
    start, end = flat.starts[best], flat.ends[best]
    rows = (b.observations[:, -1][:, None, :] == flat.observations[None]).all(-1).int().argmax(-1)
    assert ((rows >= start) & (rows < end)).all()


# ---------------------------------------------------------------- a new head, added the documented way
# The whole of a head: one model module (config + HeadModel), one policy module, one registry entry.
# Everything else (trainer, checkpoints, Hub save/load, make_policy) takes it unchanged.

@dataclasses.dataclass(frozen=True)
class LinearConfig:  # model module: the config ...
    scale: float = 1.0
    """Multiplies the unit action."""

    def data_needs(self) -> DataNeeds:
        return DataNeeds(context_len=1)


class LinearModel(HeadModel):  # ... and the model
    def __init__(self, cfg: LinearConfig, spec: DataSpec):
        super().__init__(cfg, spec)
        self.linear = torch.nn.Linear(spec.obs_dim, spec.act_dim)
        self.units = UnitActions(spec)

    def forward(self, batch: Batch) -> HeadOutput:
        pred = self.cfg.scale * torch.tanh(self.linear(batch.observations[:, -1]))
        return HeadOutput(torch.nn.functional.mse_loss(pred, self.units.to_unit(batch.actions[:, -1])), {})


class LinearPolicy:  # policy module
    def __init__(self, model: LinearModel, num_envs: int):
        self.model = model.eval()

    def reset(self, targets, slots, episodes=None) -> None:
        pass

    def act(self, obs, last_reward, slots, goal=None):
        with torch.no_grad():
            unit = self.model.cfg.scale * torch.tanh(self.model.linear(torch.as_tensor(obs)))
        return self.model.units.from_unit(unit).numpy()


def test_a_new_head_needs_one_model_one_policy_and_one_entry(synthetic, tmp_path, monkeypatch):
    monkeypatch.setitem(HEADS, "linear", Head(LinearConfig, LinearModel, LinearPolicy, ("linear",)))  # registry
    out = fit(TrainConfig(dataset="synthetic", out=str(tmp_path / "lin"), algo="linear", steps=30, batch_size=32,
                          warmup_steps=0, lr=1e-2, log_every=10, checkpoint_every=15),
              model_config("linear"), synthetic)
    losses = [json.loads(x)["loss"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert losses[-1] < losses[0]
    model = from_pretrained(str(out))
    assert algo_of(model) == "linear" and sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-15",
                                                                                                        "step-30"]
    policy = make_policy(model, 2)
    obs = np.random.default_rng(0).normal(size=(2, 3)).astype(np.float32)
    np.testing.assert_array_equal(policy.act(obs, np.zeros(2), np.arange(2)), LinearPolicy(model, 2).act(
        obs, np.zeros(2), np.arange(2)))
