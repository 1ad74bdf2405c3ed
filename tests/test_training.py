"""The trainer: exact resume, atomic checkpoints, option checks, schedule."""

import json

import pytest
import torch
from safetensors.torch import load_file

from seqrl.config import TrainConfig
from seqrl.data.windows import WindowSampler
from seqrl.errors import SeqrlError
from seqrl.hub import from_pretrained
from seqrl.training.checkpoints import checkpoints, read_optimizer
from seqrl.training.optim import lr_factor
from seqrl.training.trainer import fit
from tests.conftest import TINY_DT


def cfg(out, **kw):
    base = dict(dataset="synthetic", out=str(out), steps=6, batch_size=8, warmup_steps=2, checkpoint_every=3,
                log_every=2, seed=3, lr=1e-3)
    base.update(kw)
    return TrainConfig(**base)


def weights(out):
    return load_file(str(out / "model.safetensors"))


def test_resume_after_a_crash_ends_with_the_same_weights(synthetic, tmp_path, monkeypatch):
    fit(cfg(tmp_path / "straight"), TINY_DT, synthetic)

    calls = {"n": 0}
    real = WindowSampler.sample

    def crashing(self):
        calls["n"] += 1
        if calls["n"] == 5:  # after the step-3 checkpoint, during step 5
            raise RuntimeError("simulated kill")
        return real(self)

    monkeypatch.setattr(WindowSampler, "sample", crashing)
    with pytest.raises(RuntimeError, match="simulated kill"):
        fit(cfg(tmp_path / "crashed"), TINY_DT, synthetic)
    monkeypatch.setattr(WindowSampler, "sample", real)
    assert [p.name for p in checkpoints(tmp_path / "crashed")] == ["step-3"]
    fit(cfg(tmp_path / "crashed", resume=True), TINY_DT, synthetic)

    a, b = weights(tmp_path / "straight"), weights(tmp_path / "crashed")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0, msg=k)
    steps = [json.loads(line)["step"] for line in (tmp_path / "crashed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]  # no duplicated log lines from the crashed attempt


def test_checkpoint_contents_are_pickle_free_and_in_place(synthetic, tmp_path):
    out = tmp_path / "run"
    fit(cfg(out, keep_checkpoints=1), TINY_DT, synthetic)
    assert [p.name for p in checkpoints(out)] == ["step-6"]
    files = sorted(p.name for p in (out / "checkpoints" / "step-6").iterdir())
    assert files == ["config.json", "model.safetensors", "optimizer.json", "optimizer.safetensors",
                     "rng-0.safetensors", "state.json"]
    opt = read_optimizer(out / "checkpoints" / "step-6")  # safetensors + JSON: nothing to unpickle
    assert {"exp_avg", "exp_avg_sq", "step"} <= set(opt["state"][0]) and opt["param_groups"][0]["betas"] == (0.9, 0.999)
    config = json.loads((out / "config.json").read_text())
    assert config["algo"] == "dt" and config["training"]["steps"] == 6 and config["training"]["trained_steps"] == 6
    assert config["data"]["obs_shape"] == [3] and len(config["data"]["state_mean"]) == 3
    checkpoint = out / "checkpoints" / "step-6"  # also a model directory: `seqrl eval` takes it
    assert json.loads((checkpoint / "config.json").read_text())["training"]["trained_steps"] == 6
    final = from_pretrained(str(checkpoint)).state_dict()
    assert final.keys() == weights(out).keys() and all(torch.equal(v, weights(out)[k]) for k, v in final.items())


def test_incomplete_checkpoint_is_ignored(synthetic, tmp_path):
    out = tmp_path / "run"
    fit(cfg(out, steps=3), TINY_DT, synthetic)
    (out / "checkpoints" / ".tmp-step-6").mkdir()  # what a kill during a save leaves
    assert [p.name for p in checkpoints(out)] == ["step-3"]


def test_leftovers_of_a_killed_run_are_removed_and_resume_is_exact(synthetic, tmp_path, capsys):
    straight = tmp_path / "straight"
    fit(cfg(straight), TINY_DT, synthetic)
    out = tmp_path / "run"
    fit(cfg(out, steps=3), TINY_DT, synthetic)
    (out / "checkpoints" / ".tmp-step-6").mkdir()  # a kill while writing step-6
    (out / "checkpoints" / ".old-step-0").mkdir()  # a kill while removing an old checkpoint
    (out / ".save-abc").mkdir()  # a kill inside save_pretrained
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"step": 4, "lo')  # a torn last line
    fit(cfg(out, resume=True), TINY_DT, synthetic)
    assert "dropped a torn last line" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-3", "step-6"]
    assert not list(out.glob(".save-*"))
    for k, v in weights(straight).items():
        assert torch.equal(v, weights(out)[k]), k
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 3, 4, 6]  # 3: the end of the first run; the torn line is gone


def test_a_non_finite_loss_stops_training_and_keeps_the_last_checkpoint(synthetic, tmp_path, monkeypatch):
    out = tmp_path / "run"
    fit(cfg(out, steps=3), TINY_DT, synthetic)
    kept = weights(out)
    from seqrl.models.dt import DecisionTransformer

    forward = DecisionTransformer.forward

    def poisoned(self, batch):
        output = forward(self, batch)
        output.loss = output.loss * float("nan")
        return output

    monkeypatch.setattr(DecisionTransformer, "forward", poisoned)
    with pytest.raises(SeqrlError, match="training diverged at step 4: the loss is nan; .* step-3"):
        fit(cfg(out, resume=True), TINY_DT, synthetic)
    assert [p.name for p in checkpoints(out)] == ["step-3"]
    for k, v in kept.items():
        assert torch.equal(v, weights(out)[k]), k


def test_optimizer_state_round_trips_through_safetensors_and_json():
    from seqrl.training.checkpoints import optimizer_files, optimizer_state

    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW([{"params": [model.weight], "weight_decay": 0.1}, {"params": [model.bias]}],
                            betas=(0.8, 0.9))
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    tensors, settings = optimizer_files(opt.state_dict())
    back = optimizer_state(tensors, json.loads(json.dumps(settings)))
    want = opt.state_dict()
    assert back["param_groups"] == want["param_groups"]
    for i, per_param in want["state"].items():
        for name, value in per_param.items():
            assert torch.equal(back["state"][i][name], value), (i, name)


def test_resume_takes_the_same_dataset_by_another_path(synthetic, tmp_path, monkeypatch):
    synthetic.save(tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    fit(cfg(tmp_path / "run", dataset="data", steps=3), TINY_DT)
    fit(cfg(tmp_path / "run", dataset=str(tmp_path / "data"), resume=True), TINY_DT)  # absolute this time
    assert [p.name for p in checkpoints(tmp_path / "run")] == ["step-3", "step-6"]


def test_refuses_to_overwrite_a_run_and_checks_resume_options(synthetic, tmp_path):
    out = tmp_path / "run"
    fit(cfg(out, steps=3), TINY_DT, synthetic)
    with pytest.raises(SeqrlError, match="already holds a run"):
        fit(cfg(out, steps=3), TINY_DT, synthetic)
    with pytest.raises(SeqrlError, match="--lr"):
        fit(cfg(out, steps=6, lr=5e-4, resume=True), TINY_DT, synthetic)
    import dataclasses

    with pytest.raises(SeqrlError, match="--dropout 0.1 -> 0.2"):
        fit(cfg(out, steps=6, resume=True), dataclasses.replace(TINY_DT, dropout=0.2), synthetic)
    for schedule in ("cosine", "linear"):  # both decay toward --steps: a new --steps would change the past
        decaying = tmp_path / schedule
        fit(cfg(decaying, steps=3, schedule=schedule), TINY_DT, synthetic)
        with pytest.raises(SeqrlError, match="--steps 3 -> 6"):
            fit(cfg(decaying, steps=6, schedule=schedule, resume=True), TINY_DT, synthetic)


def test_resumes_a_checkpoint_written_before_a_model_option_existed(synthetic, tmp_path):
    """A model option missing from an older checkpoint's state.json counts as its default."""
    import dataclasses

    out = tmp_path / "run"
    fit(cfg(out, steps=3), TINY_DT, synthetic)
    state_file = out / "checkpoints" / "step-3" / "state.json"
    state = json.loads(state_file.read_text())
    del state["model"]["attention_band"]  # as written before --attention-band existed
    state_file.write_text(json.dumps(state))
    with pytest.raises(SeqrlError, match="--attention-band 0 -> 2"):
        fit(cfg(out, steps=6, resume=True), dataclasses.replace(TINY_DT, attention_band=2), synthetic)
    fit(cfg(out, steps=6, resume=True), TINY_DT, synthetic)
    assert [p.name for p in checkpoints(out)][-1] == "step-6"


@pytest.mark.parametrize("kw, message", [
    ({"steps": 0}, "--steps must be > 0"), ({"schedule": "step"}, "--schedule must be one of"),
    ({"ema": 1.0}, "--ema must lie in"), ({"val_fraction": 1.0}, "--val-fraction"),
    ({"mixed_precision": "int8"}, "--mixed-precision"), ({"batch_size": -1}, "--batch-size"),
])
def test_bad_options(synthetic, tmp_path, kw, message):
    with pytest.raises(SeqrlError, match=message):
        fit(cfg(tmp_path / "x", **kw), TINY_DT, synthetic)
    assert not (tmp_path / "x").exists()


def test_warmup_longer_than_training_is_warned(synthetic, tmp_path, capsys):
    fit(cfg(tmp_path / "run", steps=4, warmup_steps=8), TINY_DT, synthetic)
    assert "warning: --warmup-steps 8 exceeds --steps 4: the learning rate never reaches --lr (it ends at 50.00%" \
        in capsys.readouterr().err


def test_lr_schedule():
    c = TrainConfig(warmup_steps=10, steps=110, schedule="cosine")
    assert lr_factor(0, c) == pytest.approx(0.1) and lr_factor(9, c) == pytest.approx(1.0)
    assert lr_factor(10, c) == pytest.approx(1.0) and lr_factor(110, c) == pytest.approx(0.1)
    assert lr_factor(60, c) == pytest.approx(0.55)
    assert lr_factor(500, TrainConfig(warmup_steps=10)) == 1.0
    lin = TrainConfig(warmup_steps=10, steps=110, schedule="linear")
    assert lr_factor(10, lin) == 1.0 and lr_factor(60, lin) == pytest.approx(0.5) and lr_factor(110, lin) == 0.0


def test_ema_is_what_is_saved_and_resumes_exactly(synthetic, tmp_path):
    """With --ema the saved model is the average (by hand: avg <- d avg + (1 - d) w after every step), and a
    run resumed from a checkpoint ends with the same raw weights and the same average."""
    from seqrl.training.optim import EMA

    straight = tmp_path / "straight"
    fit(cfg(straight, ema=0.9), TINY_DT, synthetic)
    part = tmp_path / "part"
    fit(cfg(part, steps=3, ema=0.9), TINY_DT, synthetic)
    fit(cfg(part, ema=0.9, resume=True), TINY_DT, synthetic)
    for name in ("model.safetensors", "checkpoints/step-6/model.safetensors", "checkpoints/step-6/raw.safetensors"):
        a, b = load_file(str(straight / name)), load_file(str(part / name))
        assert all(torch.equal(a[k], b[k]) for k in a), name
    raw = load_file(str(straight / "checkpoints" / "step-6" / "raw.safetensors"))
    avg = load_file(str(straight / "model.safetensors"))
    assert any(not torch.equal(raw[k], avg[k]) for k in raw if k.endswith("weight"))
    model = torch.nn.Linear(2, 1)
    ema = EMA(model, 0.9)
    start = model.weight.detach().clone()
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)
    torch.testing.assert_close(ema.shadow["weight"], start + 0.1)
    with ema.applied(model):
        torch.testing.assert_close(model.weight, start + 0.1)
    torch.testing.assert_close(model.weight, start + 1.0)


def test_validation_loss_is_logged_on_held_out_episodes(synthetic, tmp_path):
    from seqrl.training.trainer import split_validation

    train, held = split_validation(synthetic, 0.4, seed=3)
    assert len(train) == 3 and len(held) == 2
    kept = {id(e) for e in train.episodes} | {id(e) for e in held.episodes}
    assert kept == {id(e) for e in synthetic.episodes}  # a partition
    out = tmp_path / "run"
    fit(cfg(out, val_fraction=0.4), TINY_DT, synthetic)
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(x["val/loss"] > 0 for x in logged) and len({x["val/loss"] for x in logged}) > 1
    assert all(x["val/action_mse"] == pytest.approx(x["val/loss"]) for x in logged)  # DT's loss is its action MSE
    again = tmp_path / "again"
    fit(cfg(again, val_fraction=0.4), TINY_DT, synthetic)
    assert [json.loads(x)["val/loss"] for x in (again / "metrics.jsonl").read_text().splitlines()] == [
        x["val/loss"] for x in logged]


def test_bf16_mixed_precision_trains(synthetic, tmp_path):
    fit(cfg(tmp_path / "bf16", steps=2, mixed_precision="bf16"), TINY_DT, synthetic)
    w = weights(tmp_path / "bf16")
    assert all(torch.isfinite(v).all() and v.dtype == torch.float32 for v in w.values())


def test_an_unusable_tracker_is_refused_before_training(synthetic, tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SeqrlError, match="--log-with wandb needs the wandb package"):
        fit(cfg(tmp_path / "run", log_with="wandb"), TINY_DT, synthetic)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("tracker", ["tensorboard", "wandb"])
def test_trackers_log_offline(synthetic, tmp_path, monkeypatch, tracker):
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    fit(cfg(out, steps=2, log_every=1, log_with=tracker), TINY_DT, synthetic)
    if tracker == "tensorboard":
        assert list(out.rglob("events.out.tfevents.*"))
    else:
        runs = list((out / "wandb").glob("offline-run-*"))
        assert runs and list(runs[0].glob("*.wandb"))
