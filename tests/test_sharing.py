"""Datasets to the Hub (dry run) and to Minari, and back, unchanged."""

import numpy as np
import pytest

from seqrl.cli import main
from seqrl.data.episodes import Episodes
from seqrl.data.importers import load_source
from seqrl.errors import SeqrlError


def assert_same_episodes(a: Episodes, b: Episodes) -> None:
    assert len(a) == len(b)
    for x, y in zip(a.episodes, b.episodes):
        assert set(x) == set(y)
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
            assert x[k].dtype == y[k].dtype, k


def test_collected_episodes_keep_their_final_observation(reacher_data):
    data = load_source(str(reacher_data))
    assert data.has_final_observations
    ep = data.episodes[0]
    assert ep["final_observation"].shape == ep["observations"].shape[1:]
    assert not np.array_equal(ep["final_observation"], ep["observations"][-1])  # the step after the last one


def test_data_push_dry_run_reads_back_identically(reacher_data, tmp_path, monkeypatch):
    up = str(tmp_path / "up")
    assert main(["data", "push", str(reacher_data), "--repo-id", "user/reacher", "--dry-run", up]) == 0
    files = sorted(str(p.relative_to(tmp_path / "up")) for p in (tmp_path / "up").rglob("*") if p.is_file())
    assert files == ["README.md", "data/train-00000-of-00001.parquet", "seqrl_dataset.json"]
    card = (tmp_path / "up" / "README.md").read_text()
    assert "reinforcement-learning" in card and "seqrl train --dataset user/reacher" in card
    original = load_source(str(reacher_data))
    assert_same_episodes(load_source(str(tmp_path / "up")), original)
    import huggingface_hub  # the same folder as a Hub snapshot: `--dataset user/reacher`

    monkeypatch.setattr(huggingface_hub, "snapshot_download", lambda repo, repo_type, allow_patterns: str(
        tmp_path / "up"))
    pulled = load_source("user/reacher")
    assert_same_episodes(pulled, original)
    assert pulled.metadata["env_id"] == "Reacher-v5"


def test_minari_export_opens_in_minari_and_reimports_equal(reacher_data, tmp_path, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["data", "export", str(reacher_data), "--format", "minari", "--dataset-id",
                 "seqrltest/reacher/mixed-v0"]) == 0
    ds = minari.load_dataset("seqrltest/reacher/mixed-v0")
    original = load_source(str(reacher_data))
    assert ds.total_episodes == len(original) and ds.total_steps == int(original.lengths.sum())
    first = next(ds.iterate_episodes())
    assert len(first.observations) == len(first.rewards) + 1  # Minari's T + 1 observations
    back = load_source("seqrltest/reacher/mixed-v0")
    for x, y in zip(original.episodes, back.episodes):
        for k in ("observations", "actions", "rewards", "terminations", "truncations", "final_observation"):
            np.testing.assert_allclose(x[k], y[k], rtol=0, atol=0, err_msg=k)


def test_minari_export_needs_final_observations(synthetic, tmp_path):
    from seqrl.data.sharing import export_minari

    synthetic.metadata["env_id"] = "Reacher-v5"
    with pytest.raises(SeqrlError, match="no final observation"):
        export_minari(synthetic, "seqrltest/x/y-v0")


def test_a_minari_id_that_is_not_local_is_one_line_offline(tmp_path, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setattr(minari, "download_dataset", lambda i: (_ for _ in ()).throw(ConnectionError("no network")))
    with pytest.raises(SeqrlError, match="is not downloaded here and could not be fetched .no network.; on a "
                                         "machine with a network run `minari download mujoco/hopper/medium-v0`"):
        load_source("mujoco/hopper/medium-v0")
