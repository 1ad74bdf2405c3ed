"""Each importer on a small file written here in that format; validation errors name episode and field."""

import h5py
import numpy as np
import pytest

from seqrl.data.episodes import Episodes, validate
from seqrl.data.importers import load_source
from seqrl.errors import SeqrlError


def write_d4rl(path, n_obs=11, env_id="Hopper-v5"):
    # three episodes: terminated at 3, timed out at 7, cut off (neither flag) at 10
    n = 10
    rng = np.random.default_rng(0)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[2] = True
    timeouts[6] = True
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, n_obs)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        f["rewards"] = np.arange(n, dtype=np.float32)
        f["terminals"] = terminals
        f["timeouts"] = timeouts
        if env_id:
            f.attrs["env_id"] = env_id


def test_d4rl_hdf5_splits_and_keeps_termination_apart(tmp_path):
    p = tmp_path / "hopper-test.hdf5"
    write_d4rl(p)
    data = load_source(str(p))
    assert data.lengths.tolist() == [3, 4, 3]
    assert [e["terminations"][-1] for e in data.episodes] == [True, False, False]
    assert [e["truncations"][-1] for e in data.episodes] == [False, True, True]
    np.testing.assert_allclose(data.returns, [0 + 1 + 2, 3 + 4 + 5 + 6, 7 + 8 + 9])
    assert data.metadata["env_id"] == "Hopper-v5"
    assert data.metadata["observation_space"]["shape"] == [11]
    assert data.metadata["ref_max_return"] == pytest.approx(3234.3)
    s = data.summary()
    assert s["episodes"] == 3 and s["transitions"] == 10 and s["normalized_max"] is not None


def test_d4rl_shape_mismatch_with_env_is_an_error(tmp_path):
    p = tmp_path / "hopper-bad.hdf5"
    write_d4rl(p, n_obs=5)
    with pytest.raises(SeqrlError, match=r"field .observations. has per-step shape \(5,\), expected \(11,\).*"
                                         "observation space"):
        load_source(str(p))


def test_hub_parquet_schema(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = {"observations": [[[0.0] * 11] * 3, [[1.0] * 11] * 2], "actions": [[[0.1] * 3] * 3, [[0.2] * 3] * 2],
            "rewards": [[1.0, 2.0, 3.0], [5.0, 5.0]], "dones": [[False, False, True], [False, False]]}
    p = tmp_path / "hopper-medium-v2.parquet"
    pq.write_table(pa.table(rows), p)
    data = load_source(str(p))
    assert data.lengths.tolist() == [3, 2]
    assert data.episodes[0]["terminations"].tolist() == [False, False, True]
    assert data.episodes[1]["truncations"].tolist() == [False, True]
    assert data.metadata["env_id"] == "Hopper-v5"


def test_minari_local_dataset(tmp_path, monkeypatch):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = gym.make("Pendulum-v1")
    buffers = []
    for i, n in enumerate([4, 6]):
        obs, _ = env.reset(seed=i)
        o, a, r, te, tr = [obs], [], [], [], []
        for t in range(n):
            act = env.action_space.sample()
            obs, rew, _, _, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew)
            te.append(i == 0 and t == n - 1), tr.append(i == 1 and t == n - 1)
        buffers.append(EpisodeBuffer(observations=np.array(o), actions=np.array(a), rewards=r, terminations=te,
                                     truncations=tr))
    minari.create_dataset_from_buffers("seqrltest/pendulum/tiny-v0", buffers, env="Pendulum-v1",
                                       ref_min_score=-1500.0, ref_max_score=-100.0)
    data = load_source("seqrltest/pendulum/tiny-v0")
    assert data.lengths.tolist() == [4, 6]
    assert data.episodes[0]["observations"].shape == (4, 3)  # the final observation is dropped
    assert data.episodes[0]["terminations"][-1] and data.episodes[1]["truncations"][-1]
    assert data.metadata["env_id"] == "Pendulum-v1" and data.metadata["ref_min_return"] == -1500.0


def test_seqrl_format_round_trip(synthetic, tmp_path):
    synthetic.save(tmp_path / "ds")
    back = Episodes.load(tmp_path / "ds")
    assert len(back) == len(synthetic) and back.metadata == synthetic.metadata
    for a, b in zip(synthetic.episodes, back.episodes):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype
    with pytest.raises(SeqrlError, match="already exists"):
        synthetic.save(tmp_path / "ds")


def test_discrete_round_trip(tmp_path):
    from tests.conftest import make_episode

    eps = [make_episode(4, discrete=3), make_episode(2, discrete=3)]
    data = Episodes(eps, {"action_space": {"type": "Discrete", "n": 3}})
    data.save(tmp_path / "d")
    back = Episodes.load(tmp_path / "d")
    assert back.discrete and back.episodes[0]["actions"].dtype.kind == "i"


@pytest.mark.parametrize("mutate, message", [
    (lambda e: e[1].__setitem__("rewards", np.array([1.0, np.nan] + [0.0] * 7, np.float32)),
     "episode 1: field 'rewards' has a NaN or inf value at step 1"),
    (lambda e: e[2].__setitem__("actions", e[2]["actions"][:-1]), "episode 2: field 'actions' has 2 steps"),
    (lambda e: e.__setitem__(3, {k: v[:0] for k, v in e[3].items()}), "episode 3: empty episode"),
    (lambda e: e[0].__setitem__("observations", np.zeros((5, 4), np.float32)),
     "episode 0: field .observations.*observation space"),
    (lambda e: e[4].pop("truncations"), "episode 4: field 'truncations' is missing"),
    (lambda e: e[1]["observations"].__setitem__((2, 0), np.inf), "episode 1: field 'observations' has a NaN"),
])
def test_validation_names_episode_and_field(synthetic, mutate, message):
    mutate(synthetic.episodes)
    with pytest.raises(SeqrlError, match=message):
        validate(synthetic)


def test_missing_sources_are_clear(tmp_path):
    with pytest.raises(SeqrlError, match="does not exist"):
        load_source(str(tmp_path / "nope.hdf5"))
    with pytest.raises(SeqrlError, match="not found"):
        load_source("no-such-dataset")
    (tmp_path / "x.hdf5").write_text("not hdf5")
    with pytest.raises(SeqrlError, match="cannot read"):
        load_source(str(tmp_path / "x.hdf5"))


def test_relabelled_returns_survive_save_and_load(synthetic, tmp_path):
    for i, ep in enumerate(synthetic.episodes):
        ep["returns_to_go"] = np.full(len(ep["rewards"]), float(i), np.float32)
    synthetic.save(tmp_path / "r")
    back = Episodes.load(tmp_path / "r")
    np.testing.assert_array_equal(back.episodes[3]["returns_to_go"], np.full(12, 3.0, np.float32))
    from seqrl.data.windows import FlatEpisodes

    assert FlatEpisodes(back).returns_to_go[5:14].tolist() == [1.0] * 9  # the sampler uses them


def test_empty_parquet_episode_is_named(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = {"observations": [[[0.0] * 11], []], "actions": [[[0.1] * 3], []], "rewards": [[1.0], []],
            "dones": [[True], []]}
    pq.write_table(pa.table(rows), tmp_path / "hopper-x.parquet")
    with pytest.raises(SeqrlError, match="episode 1: empty episode"):
        load_source(str(tmp_path / "hopper-x.parquet"))
