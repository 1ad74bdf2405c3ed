"""The seqrl command in-process (`seqrl.cli.main`), train.py / eval.py as subprocesses, and one-line errors."""

import contextlib
import io
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from seqrl.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--embed-dim", "16", "--n-layer", "1", "--context-len", "4", "--batch-size", "8", "--warmup-steps", "2",
        "--threads", "1"]


def run(*args, cwd=ROOT):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def seqrl(*args) -> Result:
    """`seqrl ARGS` in this process (the console script's main), output captured; argparse's exits count."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
    return Result(code, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def trained(reacher_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "dt"
    r = seqrl("train", "--dataset", str(reacher_data), "--out", str(out), "--steps", "4", "--checkpoint-every", "2",
            "--eval-every", "4", "--eval-episodes", "2", *TINY)
    assert r.returncode == 0, r.stderr
    return out


def test_train_writes_model_config_and_checkpoints(trained):
    cfg = json.loads((trained / "config.json").read_text())
    assert cfg["training"]["steps"] == 4 and cfg["model"]["embed_dim"] == 16
    assert (trained / "model.safetensors").is_file()
    assert sorted(p.name for p in (trained / "checkpoints").iterdir()) == ["step-2", "step-4"]
    logged = [json.loads(x) for x in (trained / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/mean_return" in x for x in logged)


@pytest.mark.slow
def test_eval_json_schema(trained, tmp_path):
    out = tmp_path / "res.json"
    r = run("eval.py", str(trained), "--target", "-5", "--target", "-30", "--episodes", "3", "--num-envs", "2",
            "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "mean return" in r.stdout
    res = json.loads(out.read_text())
    assert [x["target_return"] for x in res] == [-5.0, -30.0]
    for x in res:
        assert set(x) >= {"target_return", "returns", "mean_return", "std_return", "normalized_score", "episodes",
                          "env_id", "seed"}
        assert len(x["returns"]) == 3 and x["env_id"] == "Reacher-v5" and x["normalized_score"] is None
    again = tmp_path / "again.json"
    run("eval.py", str(trained), "--target", "-5", "--episodes", "3", "--num-envs", "3", "--json", str(again))
    assert json.loads(again.read_text())[0]["returns"] == pytest.approx(res[0]["returns"], abs=1e-4)


@pytest.mark.slow
def test_resume_cli_continues(trained, tmp_path):
    import shutil

    copy = tmp_path / "dt"
    shutil.copytree(trained, copy)
    r = run("train.py", "--dataset", str(json.loads((trained / "config.json").read_text())["data"]["dataset"]),
            "--out", str(copy), "--steps", "6", "--checkpoint-every", "2", "--eval-every", "4", "--eval-episodes",
            "2", "--resume", *TINY)
    assert r.returncode == 0, r.stderr
    assert "resumed from" in r.stdout and (copy / "checkpoints" / "step-6").is_dir()


@pytest.mark.parametrize("args, message", [
    (["train", "--dataset", "x.hdf5", "--nope", "1"], "unrecognized arguments: --nope"),
    (["train", "--dataset", "missing.hdf5"], "dataset file missing.hdf5 does not exist"),
    (["train", "--algo", "ppo"], "unknown --algo 'ppo'"),
    (["train", "--dataset", "x", "--steps", "ten"], "invalid int value"),
    (["eval", "no/such/model/dir"], "not found"),
    (["collect", "--env", "NoSuchEnv-v0", "--episodes", "1", "--out", "/tmp/seqrl-never"], "cannot make env"),
    (["collect", "--env", "Reacher-v5", "--env-kwargs", "{bad", "--out", "/tmp/seqrl-never"], "not valid JSON"),
    (["frobnicate"], "unknown command"),
    (["train", "--dataset", "x.hdf5", "--n-head", "3"], "must be a positive multiple of --n-head"),
    (["train", "--dataset", "x.hdf5", "--activation", "gelu2"], "--activation 'gelu2' unknown"),
    (["train", "--dataset", "x.hdf5", "--dropout", "1.5"], "--dropout must be in [0, 1)"),
    (["train", "--algo", "bc", "--dataset", "x.hdf5", "--hidden-dim", "0"], "--hidden-dim must be >= 1"),
    (["diagnose", "--env", "seqrl/Gamble-v0", "--relabel", "magic", "--out", "/tmp/seqrl-never"], "--relabel takes"),
    (["train", "--algo", "tt", "--dataset", "x.hdf5", "--plan-window", "20"], "cannot exceed --context-len"),
    (["train", "--algo", "tt", "--dataset", "x.hdf5", "--discretization", "log"], "quantile or uniform"),
    (["train", "--algo", "tt", "--dataset", "x.hdf5", "--attn-dropout", "1.5"], "--attn-dropout must lie in [0, 1)"),
    (["train", "--dataset", "x.hdf5", "--window-anchor", "middle"], "--window-anchor must be one of end, start"),
    (["diagnose", "--env", "seqrl/Gamble-v0", "--env-kwargs", '{"arms": [[[0.5, 1]]]}', "--out", "/tmp/seqrl-never"],
     "sum to 1"),
])
def test_errors_are_one_line(args, message):
    r = seqrl(*args)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_trajectory_transformer_trains_and_plans_from_the_cli(reacher_data, tmp_path):
    out = tmp_path / "tt"
    r = seqrl("train", "--algo", "tt", "--dataset", str(reacher_data), "--out", str(out), "--steps", "3",
              "--embed-dim", "16", "--n-layer", "1", "--n-head", "2", "--context-len", "3", "--plan-window", "3",
              "--plan-context", "1", "--num-bins", "8", "--batch-size", "8", "--threads", "1")
    assert r.returncode == 0, r.stderr
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo"] == "tt" and cfg["model"]["beam_width"] == 128
    r = seqrl("eval", str(out), "--episodes", "2", "--num-envs", "2", "--max-episode-steps", "5", "--beam-width", "3",
              "--horizon", "2", "--json", str(tmp_path / "e.json"), "--threads", "1")
    assert r.returncode == 0, r.stderr
    (res,) = json.loads((tmp_path / "e.json").read_text())
    assert res["episodes"] == 2 and all(n == 5 for n in res["lengths"])
    r = seqrl("sweep", str(out), "--targets", "1", "2", "--episodes", "1", "--max-episode-steps", "3",
              "--beam-width", "2", "--horizon", "1", "--out", str(tmp_path / "sweep"), "--threads", "1")
    assert r.returncode == 0, r.stderr
    assert [r["target"] for r in json.loads((tmp_path / "sweep" / "sweep.json").read_text())["rows"]] == [1, 2]
    r = seqrl("eval", str(out), "--episodes", "1", "--plan-window", "9")  # beyond the trained context
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "--plan-window" in r.stderr
    r = seqrl("eval", str(out), "--episodes", "1", "--beam-width", "0")
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "--beam-width must be >= 1" in r.stderr
    r = seqrl("eval", str(out), "--episodes", "1", "--hold-target")
    assert r.returncode != 0 and "does not apply to a tt model" in r.stderr


def test_bad_data_is_one_line_and_writes_nothing(tmp_path):
    import h5py
    import numpy as np

    p = tmp_path / "hopper-nan.hdf5"
    with h5py.File(p, "w") as f:
        obs = np.zeros((4, 11), np.float32)
        obs[2, 3] = np.nan
        f["observations"], f["actions"] = obs, np.zeros((4, 3), np.float32)
        f["rewards"], f["terminals"] = np.zeros(4, np.float32), np.array([0, 0, 0, 1], bool)
    out = tmp_path / "out"
    r = seqrl("train", "--dataset", str(p), "--out", str(out), "--steps", "2")
    assert r.returncode == 1
    assert r.stderr.strip() == "seqrl: error: episode 0: field 'observations' has a NaN or inf value at step 2"
    assert not out.exists()


def test_data_info_and_merge(reacher_data, tmp_path):
    r = seqrl("data", "info", str(reacher_data), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["episodes"] == 24 and info["transitions"] == 24 * 50
    r = seqrl("data", "merge", str(reacher_data), str(reacher_data), "--out", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    assert json.loads(seqrl("data", "info", str(tmp_path / "m"), "--json").stdout)["episodes"] == 48


def test_sweep_outputs(trained, tmp_path):
    import csv

    out = tmp_path / "sweep"
    r = seqrl("sweep", str(trained), "--target-range", "-40", "-5", "3", "--seeds", "0", "1", "--episodes", "2",
              "--num-envs", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [(float(x["target"]), int(x["seed"])) for x in rows] == [(-40, 0), (-40, 1), (-22.5, 0), (-22.5, 1),
                                                                     (-5, 0), (-5, 1)]
    assert all(len(x["returns"].split(";")) == 2 for x in rows)
    data = json.loads((out / "sweep.json").read_text())
    assert set(data["rows"][0]) == {"target", "seed", "mean", "std", "normalized_score", "episodes", "returns"}
    assert data["data_return_max"] > data["data_return_min"]
    assert (out / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    bad = seqrl("sweep", str(trained), "--targets", "1", "--target-range", "0", "1", "2")
    assert bad.returncode == 1 and "exactly one of" in bad.stderr


@pytest.mark.slow
def test_video_is_recorded_or_skipped_with_a_message(trained, tmp_path):
    r = run("eval.py", str(trained), "--target", "-5", "--episodes", "1", "--video", str(tmp_path / "vid"))
    assert r.returncode == 0, r.stderr
    assert "mean return" in r.stdout
    videos = list((tmp_path / "vid").glob("*.mp4"))
    assert (videos and videos[0].stat().st_size > 1000) or "without video" in r.stdout


def test_collect_with_a_trained_model(trained, tmp_path):
    r = seqrl("collect", "--env", "Reacher-v5", "--policy", f"model:{trained}", "--target", "-5", "--episodes", "2",
              "--out", str(tmp_path / "d"))
    assert r.returncode == 0, r.stderr
    info = json.loads(seqrl("data", "info", str(tmp_path / "d"), "--json").stdout)
    assert info["episodes"] == 2 and info["transitions"] == 100


@pytest.mark.slow
def test_two_process_ddp_training_resumes_exactly(reacher_data, tmp_path):
    """torchrun with 2 CPU processes (gloo): per-process RNG state, and a resumed run matches a straight one."""

    import torch
    from safetensors.torch import load_file

    def launch(out, steps, resume=False):
        env = {**os.environ, "ACCELERATE_USE_CPU": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
               "-m", "seqrl", "train", "--dataset", str(reacher_data), "--out", str(out), "--steps", str(steps),
               "--checkpoint-every", "2", *TINY] + (["--resume"] if resume else [])
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    launch(tmp_path / "straight", 4)
    assert {p.name for p in (tmp_path / "straight" / "checkpoints" / "step-4").iterdir()} >= {
        "rng-0.safetensors", "rng-1.safetensors"}
    assert json.loads((tmp_path / "straight" / "checkpoints" / "step-4" / "state.json").read_text())[
        "num_processes"] == 2
    launch(tmp_path / "part", 2)
    launch(tmp_path / "part", 4, resume=True)
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0, msg=k)


def test_file_system_errors_are_one_line(trained, tmp_path):
    (tmp_path / "adir").mkdir()
    r = seqrl("eval", trained, "--target", "-5", "--episodes", "1", "--json", tmp_path / "adir")
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "adir: it is a directory" in r.stderr and list((tmp_path / "adir").iterdir()) == []


@pytest.mark.slow
def test_push_dry_run_evaluates_records_and_writes_the_upload(trained, tmp_path):
    """`seqrl push --dry-run` writes exactly the upload: config, weights, card, the evaluation it ran, a replay."""
    import shutil

    from huggingface_hub import ModelCard

    model = tmp_path / "m"
    shutil.copytree(trained, model)
    r = seqrl("push", model, "--repo-id", "user/dt-reacher", "--target", "-5", "--target", "-20", "--episodes", "2",
              "--video", "--dry-run", tmp_path / "up")
    assert r.returncode == 0, r.stderr
    files = sorted(str(p.relative_to(tmp_path / "up")) for p in (tmp_path / "up").rglob("*") if p.is_file())
    assert files == ["README.md", "config.json", "evals/push.json", "model.safetensors", "replay.mp4"]
    assert (tmp_path / "up" / "replay.mp4").stat().st_size > 1000
    card = ModelCard.load(tmp_path / "up" / "README.md")
    meta = card.data.to_dict()
    assert meta["library_name"] == "seqrl" and meta["license"] == "apache-2.0" and "datasets" not in meta
    result = meta["model-index"][0]["results"][0]
    assert result["dataset"]["name"] == "Reacher-v5" and result["metrics"][0]["type"] == "mean_reward"
    assert result["metrics"][0]["args"]["episodes"] == 2 and result["metrics"][0]["args"]["max_episode_steps"] == 50
    assert str(tmp_path) not in card.text and "seqrl eval user/dt-reacher" in card.text
    assert json.loads((model / "evals" / "push.json").read_text()) == json.loads(
        (tmp_path / "up" / "evals" / "push.json").read_text())
