"""Shared fixtures: tiny datasets and tiny models, all made here (no shared/ data, no network)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
torch.set_num_threads(1)

from seqrl.data.episodes import Episodes  # noqa: E402
from seqrl.models.dt import DTConfig  # noqa: E402

TINY_DT = DTConfig(embed_dim=16, n_layer=1, n_head=1, dropout=0.1, context_len=4)


def make_episode(length: int, obs_dim: int = 3, act_dim: int = 2, rng=None, terminated: bool = True,
                 discrete: int = 0) -> dict[str, np.ndarray]:
    rng = rng or np.random.default_rng(0)
    term = np.zeros(length, bool)
    trunc = np.zeros(length, bool)
    (term if terminated else trunc)[-1] = True
    actions = (rng.integers(0, discrete, length) if discrete
               else rng.uniform(-1, 1, (length, act_dim)).astype(np.float32))
    return {"observations": rng.normal(size=(length, obs_dim)).astype(np.float32), "actions": actions,
            "rewards": rng.normal(size=length).astype(np.float32), "terminations": term, "truncations": trunc}


@pytest.fixture
def synthetic() -> Episodes:
    """Five continuous-action episodes of different lengths, no env."""
    rng = np.random.default_rng(1)
    eps = [make_episode(n, rng=rng, terminated=i % 2 == 0) for i, n in enumerate([5, 9, 3, 12, 7])]
    md = {"action_space": {"type": "Box", "shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0]},
          "observation_space": {"type": "Box", "shape": [3], "low": [-np.inf] * 3, "high": [np.inf] * 3}}
    return Episodes(eps, md)


@pytest.fixture(scope="session")
def reacher_data(tmp_path_factory):
    """A small Reacher-v5 dataset from the scripted expert at two noise levels (real `seqrl collect`)."""
    from seqrl.data.episodes import merge_episodes
    from seqrl.evaluation.collect import collect

    root = tmp_path_factory.mktemp("reacher")
    _, good = collect("Reacher-v5", "expert:0.1", 12, str(root / "good"), seed=0, num_envs=4)
    _, bad = collect("Reacher-v5", "expert:1.0", 12, str(root / "bad"), seed=100, num_envs=4)
    path = root / "mixed"
    merge_episodes([good, bad]).save(path)
    return path
