"""Goal-conditioned data: PointMaze collection, goal fields through storage, Minari dict import, RvS-G goals."""

import numpy as np
import pytest
import torch

from seqrl.data.episodes import Episodes
from seqrl.data.importers import load_source
from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes, WindowSampler
from seqrl.errors import SeqrlError
from seqrl.evaluation.collect import collect
from seqrl.heads import make_policy, model_config
from seqrl.models.rvs import RvSModel

ENV = "PointMaze_UMaze-v3"


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    path = tmp_path_factory.mktemp("maze") / "pm"
    _, data = collect(ENV, "expert:0.2", 4, str(path), seed=0, num_envs=2, max_episode_steps=60)
    return path, data


def test_pointmaze_expert_and_goal_fields_round_trip(maze):
    path, data = maze
    assert data.has_goals and data.metadata["observation_space"]["shape"] == [4]
    assert data.metadata["goal_space"]["shape"] == [2]
    ep = data.episodes[0]
    assert ep["observations"].shape == (60, 4) and ep["achieved_goal"].shape == (60, 2)
    np.testing.assert_allclose(ep["achieved_goal"], ep["observations"][:, :2], atol=1e-6)  # point's position
    assert (ep["desired_goal"] == ep["desired_goal"][0]).all()
    back = Episodes.load(path)
    np.testing.assert_array_equal(back.episodes[3]["desired_goal"], data.episodes[3]["desired_goal"])
    assert back.has_goals


def test_expert_reaches_goals_that_random_misses():
    from seqrl.envs import make_env
    from seqrl.evaluation.rollout import rollout
    from seqrl.policies.behaviour import make_behaviour_policy

    env = make_env(ENV)
    rates = {}
    for spec in ("random", "expert"):
        policy = make_behaviour_policy(spec, ENV, [env], 0)
        rates[spec] = np.mean(rollout(policy, ENV, 32, num_envs=8).successes)
    assert rates["expert"] == 1.0 and rates["random"] < 0.5


def test_hindsight_goals_are_future_achieved_goals(maze):
    _, data = maze
    flat = FlatEpisodes(data)
    b = WindowSampler(flat, 1, 512, seed=0, hindsight_goals=True).sample()
    assert b.goals.shape == (512, 2)
    last = (b.observations[:, -1][:, None, :] == flat.observations[None]).all(-1).int().argmax(-1)
    goal_at = (b.goals[:, None, :] == flat.goal_source[None]).all(-1).float()
    # the goal equals the achieved goal of some step at or after the sampled one, within its episode
    steps = torch.arange(len(flat))
    ok = (goal_at * ((steps[None] >= last[:, None]) & (steps[None] < flat.episode_end[last][:, None]))).sum(-1) > 0
    assert ok.all()


def test_rvs_g_uses_the_env_goal_unless_given_one(maze):
    _, data = maze
    model = RvSModel(model_config("rvs-g", hidden_dim=8), DataSpec.from_episodes(data, "pm"))
    assert model.spec.goal_dim == 2 and len(model.goal_index) == 2
    seen = []
    model.act = lambda obs, outcome: (seen.append(outcome.clone()), torch.zeros(len(obs), 2))[1]
    policy = make_policy(model, 2)
    policy.reset(np.zeros(2), np.arange(2))
    policy.act(np.zeros((2, 4), np.float32), np.zeros(2), np.arange(2), goal=np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert seen[-1].tolist() == [[1.0, 2.0], [3.0, 4.0]]
    fixed = make_policy(model, 2, goal=[0.5, 0.5])
    fixed.reset(np.zeros(2), np.arange(2))
    fixed.act(np.zeros((2, 4), np.float32), np.zeros(2), np.arange(2), goal=np.ones((2, 2)))
    assert seen[-1].tolist() == [[0.5, 0.5], [0.5, 0.5]]
    with pytest.raises(SeqrlError, match="needs a goal"):
        p = make_policy(model, 1)
        p.reset(np.zeros(1), np.arange(1))
        p.act(np.zeros((1, 4), np.float32), np.zeros(1), np.arange(1))


def test_minari_goal_dataset(tmp_path, monkeypatch, maze):
    import minari
    from minari.data_collector import EpisodeBuffer

    from seqrl.envs import make_env

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = make_env(ENV, max_episode_steps=5)
    obs, _ = env.reset(seed=0)
    keys = ("observation", "achieved_goal", "desired_goal")
    o = {k: [obs[k]] for k in keys}
    a, r = [], []
    for _ in range(5):
        act = env.action_space.sample()
        obs, rew, *_ = env.step(act)
        for k in keys:
            o[k].append(obs[k])
        a.append(act)
        r.append(rew)
    buf = EpisodeBuffer(observations={k: np.array(v) for k, v in o.items()}, actions=np.array(a), rewards=r,
                        terminations=[False] * 5, truncations=[False] * 4 + [True])
    minari.create_dataset_from_buffers("seqrltest/maze/tiny-v0", [buf], env=env.spec)
    data = load_source("seqrltest/maze/tiny-v0")
    assert data.has_goals and data.episodes[0]["observations"].shape == (5, 4)
    assert data.episodes[0]["desired_goal"].shape == (5, 2) and data.metadata["goal_space"]["shape"] == [2]
