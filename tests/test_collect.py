import numpy as np
import pytest

from seqrl.data.episodes import Episodes
from seqrl.envs import make_env
from seqrl.errors import SeqrlError
from seqrl.evaluation.collect import collect
from seqrl.evaluation.rollout import rollout
from seqrl.policies.behaviour import make_behaviour_policy


def test_reacher_expert_beats_random_and_noise_grades_quality():
    env = make_env("Reacher-v5")
    means = {}
    for spec in ("random", "expert", "expert:0.5"):
        policy = make_behaviour_policy(spec, "Reacher-v5", [env], 0)
        means[spec] = np.mean(rollout(policy, "Reacher-v5", 8, num_envs=4).returns)
    assert means["expert"] > means["expert:0.5"] > means["random"]
    assert means["expert"] > -8


def test_collected_dataset_schema_and_bounds(reacher_data):
    data = Episodes.load(reacher_data)
    assert len(data) == 24 and data.metadata["env_id"] == "Reacher-v5"
    ep = data.episodes[-1]  # noise std 1.0: clipping must hold
    assert ep["observations"].shape == (50, 10) and ep["actions"].shape == (50, 2)
    assert np.abs(ep["actions"]).max() <= 1.0
    assert ep["truncations"][-1] and not ep["terminations"].any()


def test_collect_is_deterministic_and_independent_of_num_envs(tmp_path):
    _, a = collect("Reacher-v5", "expert:0.3", 3, str(tmp_path / "a"), seed=5, num_envs=1)
    _, b = collect("Reacher-v5", "expert:0.3", 3, str(tmp_path / "b"), seed=5, num_envs=1)
    np.testing.assert_array_equal(a.episodes[2]["actions"], b.episodes[2]["actions"])
    for policy in ("expert:0.3", "random"):
        _, c = collect("Reacher-v5", policy, 3, str(tmp_path / f"c-{policy}"), seed=5, num_envs=3)
        _, d = collect("Reacher-v5", policy, 3, str(tmp_path / f"d-{policy}"), seed=5, num_envs=1)
        np.testing.assert_allclose(c.returns, d.returns)
        np.testing.assert_array_equal(c.episodes[1]["actions"], d.episodes[1]["actions"])


@pytest.mark.parametrize("spec, message", [("expert:abc", "needs a number"), ("expert:-1", ">= 0"),
                                           ("greedy", "unknown --policy")])
def test_bad_policies(spec, message, tmp_path):
    with pytest.raises(SeqrlError, match=message):
        collect("Reacher-v5", spec, 2, str(tmp_path / "x"))
    assert not (tmp_path / "x").exists()


def test_no_expert_for_env(tmp_path):
    with pytest.raises(SeqrlError, match="no scripted expert for Pendulum-v1"):
        collect("Pendulum-v1", "expert", 2, str(tmp_path / "x"))
