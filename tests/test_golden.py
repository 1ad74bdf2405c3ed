"""Golden numbers per head: losses of a few seeded training steps and the actions of the trained policy.

Each case trains a tiny model through `fit` (the one trainer) on a fixed synthetic dataset, then rolls its
policy over a fixed observation/reward sequence. The figures are compared with `tests/golden/<case>.json`,
so any change to training or acting numerics shows here. After a deliberate change, regenerate with

    SEQRL_UPDATE_GOLDEN=1 pytest tests/test_golden.py

and say in the commit why the numbers moved.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from seqrl.config import TrainConfig
from seqrl.data.episodes import Episodes
from seqrl.heads import make_policy, model_config
from seqrl.hub import from_pretrained
from seqrl.training.trainer import fit

GOLDEN = Path(__file__).parent / "golden"
STEPS = 4
ACT_STEPS = 3
TINY_TRAIN = dict(steps=STEPS, batch_size=6, warmup_steps=2, log_every=1, checkpoint_every=STEPS, seed=3)

CASES = {
    "dt": ("dt", dict(embed_dim=16, n_layer=2, n_head=2, context_len=4, return_scale=10.0), {}),
    "dt-banded": ("dt", dict(embed_dim=16, n_layer=2, n_head=1, context_len=4, attention_band=2,
                             return_scale=10.0), {}),
    "tt": ("tt", dict(embed_dim=16, n_layer=1, n_head=2, context_len=3, num_bins=6, beam_width=3, horizon=2,
                      plan_context=1, plan_window=3, attn_dropout=0.1), {}),
    "tt-banded": ("tt", dict(embed_dim=16, n_layer=1, n_head=2, context_len=3, num_bins=6, beam_width=3, horizon=3,
                             plan_context=1, plan_window=2, attention_band=1), {}),
    "rvs-r": ("rvs-r", dict(hidden_dim=32, n_layers=2), {}),
    "rvs-g": ("rvs-g", dict(hidden_dim=32, n_layers=2, goal_dims=[0, 1]), {}),
    "bc": ("bc", dict(hidden_dim=32, n_layers=2), {"top_percent": 50.0}),
}


def golden_data() -> Episodes:
    """Six continuous-action episodes from a fixed generator (obs 3, act 2, lengths 4-11)."""
    rng = np.random.default_rng(2024)
    episodes = []
    for i, n in enumerate([6, 11, 4, 9, 7, 5]):
        term = np.zeros(n, bool)
        trunc = np.zeros(n, bool)
        (term if i % 2 == 0 else trunc)[-1] = True
        episodes.append({"observations": rng.normal(size=(n, 3)).astype(np.float32),
                         "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                         "rewards": rng.uniform(0, 2, n).astype(np.float32), "terminations": term,
                         "truncations": trunc})
    md = {"action_space": {"type": "Box", "shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0]},
          "observation_space": {"type": "Box", "shape": [3], "low": [-np.inf] * 3, "high": [np.inf] * 3}}
    return Episodes(episodes, md)


def run_case(name: str, tmp_path: Path) -> dict:
    algo, model_values, train_values = CASES[name]
    out = tmp_path / name
    cfg = TrainConfig(dataset="golden", out=str(out), algo=algo, threads=1, **{**TINY_TRAIN, **train_values})
    fit(cfg, model_config(algo, **model_values), golden_data())
    losses = [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()
              if "loss" in json.loads(line)]
    model = from_pretrained(str(out))
    policy = make_policy(model, 2)
    rng = np.random.default_rng(7)
    policy.reset(np.array([5.0, 8.0]), np.array([0, 1]), episodes=np.array([0, 1]))
    actions = []
    for _ in range(ACT_STEPS):
        obs = rng.normal(size=(2, 3)).astype(np.float32)
        reward = rng.uniform(0, 2, 2)
        goal = rng.normal(size=(2, 2)).astype(np.float32)  # read by RvS-G only
        actions.append(np.asarray(policy.act(obs, reward, np.array([0, 1]), goal=goal)).tolist())
    return {"losses": losses, "actions": actions}


@pytest.mark.parametrize("name", list(CASES))
def test_golden(name, tmp_path):
    got = run_case(name, tmp_path)
    path = GOLDEN / f"{name}.json"
    if os.environ.get("SEQRL_UPDATE_GOLDEN"):
        GOLDEN.mkdir(exist_ok=True)
        path.write_text(json.dumps(got, indent=1) + "\n")
    assert path.is_file(), f"no golden file {path}; run with SEQRL_UPDATE_GOLDEN=1 once"
    want = json.loads(path.read_text())
    assert len(got["losses"]) == STEPS
    np.testing.assert_allclose(got["losses"], want["losses"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["actions"], want["actions"], rtol=1e-5, atol=1e-5)
