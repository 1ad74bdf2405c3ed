"""Model card and push, offline: the card re-parses with ModelCard.load; the upload sends exactly these files."""

import json

import pytest
import torch
from huggingface_hub import ModelCard

from seqrl.data.spec import DataSpec
from seqrl.errors import SeqrlError
from seqrl.hub import EVALS_DIR, from_pretrained, push_to_hub, save_pretrained
from seqrl.models.dt import DecisionTransformer
from tests.conftest import TINY_DT


class FakeApi:
    def __init__(self):
        self.calls = []

    def create_repo(self, repo_id, repo_type, exist_ok, private):
        assert repo_type == "model"
        self.calls.append(("create_repo", repo_id))

    def create_commit(self, repo_id, repo_type, operations, commit_message):
        assert repo_type == "model"
        self.calls.append(("create_commit", repo_id, operations))


@pytest.fixture
def saved(synthetic, tmp_path):
    synthetic.metadata["env_id"] = "Hopper-v5"
    torch.manual_seed(0)
    model = DecisionTransformer(TINY_DT, DataSpec.from_episodes(synthetic, "user/hopper-data"))
    save_pretrained(model, tmp_path / "m")
    results = [{"target_return": 3600.0, "returns": [1500.0, 1700.0], "mean_return": 1600.0, "std_return": 100.0,
                "normalized_score": 49.8, "episodes": 2, "env_id": "Hopper-v5", "seed": 0}]
    (tmp_path / "m" / EVALS_DIR).mkdir()
    (tmp_path / "m" / EVALS_DIR / "paper.json").write_text(json.dumps(results))
    smoke = [{**results[0], "mean_return": 5.0, "episodes": 1}]
    (tmp_path / "m" / EVALS_DIR / "smoke.json").write_text(json.dumps(smoke))
    return tmp_path / "m"


def test_push_sends_config_weights_card_and_results(saved, tmp_path):
    api = FakeApi()
    files = push_to_hub(str(saved), "user/dt-hopper", api=api, eval_name="paper")
    assert files == ["config.json", "model.safetensors", "README.md", "evals/paper.json"]
    (_, repo), (_, repo2, ops) = api.calls
    assert repo == repo2 == "user/dt-hopper"
    card_bytes = next(op.path_or_fileobj for op in ops if op.path_in_repo == "README.md")
    (tmp_path / "README.md").write_bytes(card_bytes)
    card = ModelCard.load(tmp_path / "README.md")
    data = card.data.to_dict()
    assert data["library_name"] == "seqrl"
    assert {"reinforcement-learning", "decision-transformer", "Hopper-v5"} <= set(data["tags"])
    assert data["datasets"] == ["user/hopper-data"]
    metrics = data["model-index"][0]["results"][0]["metrics"]
    assert metrics[0]["value"] == "1600.00 +/- 100.00" and metrics[1]["value"] == 49.8


def test_push_takes_the_newest_saved_evaluation_unless_named(saved):
    import os

    os.utime(saved / EVALS_DIR / "paper.json", (1, 1))  # smoke.json is now the newer one
    assert push_to_hub(str(saved), "user/x", api=FakeApi())[-1] == "evals/smoke.json"
    with pytest.raises(SeqrlError, match="nope.json does not exist"):
        push_to_hub(str(saved), "user/x", api=FakeApi(), eval_name="nope")


def test_load_from_a_downloaded_snapshot(saved, monkeypatch):
    import huggingface_hub

    asked = {}

    def download(repo_id, revision=None, allow_patterns=None):
        asked.update(repo_id=repo_id, revision=revision, patterns=allow_patterns)
        return str(saved)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", download)
    model = from_pretrained("user/dt-hopper", revision="v1")
    assert asked["revision"] == "v1" and "model.safetensors" in asked["patterns"]
    assert model.spec.env_id == "Hopper-v5"


def test_bad_model_paths(tmp_path):
    with pytest.raises(SeqrlError, match="not a saved seqrl model"):
        from_pretrained(str(tmp_path))
    with pytest.raises(SeqrlError, match="not found"):
        from_pretrained("./missing/dir/x")
