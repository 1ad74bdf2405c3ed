"""The fuzz table: malformed inputs across every command, each a one-line error, never a traceback.

Each case builds its bad input under a fresh directory, runs `seqrl.cli.main` in this process and checks:
a non-zero exit, exactly one line on stderr naming what is wrong (the case's expected text), no
traceback, and no new file where the command would have written (its --out, or the run it resumes).
"""

from __future__ import annotations

import contextlib
import io
import json
import pickle
import shutil
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest

from seqrl.cli import main

TINY = ["--embed-dim", "16", "--n-layer", "1", "--context-len", "4", "--batch-size", "8", "--warmup-steps", "1",
        "--threads", "1"]


def cli(*args) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
    return code, err.getvalue()


def files_under(path: Path) -> set[str]:
    return {str(p.relative_to(path)) for p in path.rglob("*")} if path.exists() else set()


@pytest.fixture(scope="module")
def world(reacher_data, tmp_path_factory):
    """A tiny trained Reacher DT run (model + checkpoints) and a good D4RL-format file, made once."""
    root = tmp_path_factory.mktemp("fuzz")
    run = root / "run"
    code, err = cli("train", "--dataset", reacher_data, "--out", run, "--steps", "2", "--checkpoint-every", "1",
                    *TINY)
    assert code == 0, err
    good = root / "hopper-good.hdf5"
    write_hdf5(good)
    return {"data": Path(reacher_data), "run": run, "good_hdf5": good}


def write_hdf5(path: Path, n: int = 6, **override) -> Path:
    fields = {"observations": np.zeros((n, 11), np.float32), "actions": np.zeros((n, 3), np.float32),
              "rewards": np.ones(n, np.float32), "terminals": np.eye(1, n, n - 1, dtype=bool)[0]}
    fields.update(override)
    with h5py.File(path, "w") as f:
        for k, v in fields.items():
            if isinstance(v, str) and v == "group":
                f.create_group(k)
            elif v is not None:
                f[k] = v
    return path


def garbage(path: Path, text: bytes = b"this is not what it claims to be\x00\xff") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text)
    return path


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def copy_model(w, d: Path) -> Path:
    """A model directory (config.json + model.safetensors) copied from the trained run."""
    m = d / "model"
    m.mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copy(w["run"] / name, m / name)
    return m


def copy_run(w, d: Path) -> Path:
    run = d / "run"
    shutil.copytree(w["run"], run)
    return run


def resume_args(w, run: Path) -> list:
    return ["train", "--dataset", w["data"], "--out", run, "--steps", "3", "--checkpoint-every", "1", "--resume",
            *TINY]


def hub_dataset(d: Path, **columns) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    row = {"observations": [[0.0] * 11] * 3, "actions": [[0.0] * 3] * 3, "rewards": [1.0] * 3,
           "dones": [False, False, True]}
    row.update(columns)
    path = d / "hopper-hub.parquet"
    pq.write_table(pa.Table.from_pylist([{k: v for k, v in row.items() if v is not None}]), path)
    return path


def seqrl_dataset(w, d: Path) -> Path:
    path = d / "ds"
    shutil.copytree(w["data"], path)
    return path


def write_last(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


Case = Callable[[dict, Path], tuple[list, Path | None]]  # (world, dir) -> (argv, where nothing may appear)
OUT = "out"


def train(src_args: list, d: Path, *extra) -> tuple[list, Path]:
    return ["train", *src_args, "--out", d / OUT, "--steps", "2", *extra], d / OUT


def train_good(w, d, *extra):
    return train(["--dataset", w["data"]], d, *TINY, *extra)


def data_info(path) -> tuple[list, None]:
    return ["data", "info", path], None


def evaluate(w, d, *extra, model=None) -> tuple[list, Path]:
    return ["eval", model or copy_model(w, d), "--episodes", "1", "--json", d / OUT / "res.json", *extra], d / OUT


def sweep(w, d, *extra) -> tuple[list, Path]:
    return ["sweep", copy_model(w, d), "--episodes", "1", "--out", d / OUT, *extra], d / OUT


def collect(*extra, d) -> tuple[list, Path]:
    return ["collect", "--episodes", "2", "--out", d / OUT, *extra], d / OUT


def corrupt_run(w, d, name: str, damage: Callable[[Path], object]):
    run = copy_run(w, d)
    damage(run / "checkpoints" / "step-2" / name)
    return resume_args(w, run), run


class Evil:
    """A pickle payload that would run code if unpickled without weights_only."""

    def __reduce__(self):
        return (print, ("unpickled!",))


def legacy_optimizer(w, d):
    run = copy_run(w, d)
    step = run / "checkpoints" / "step-2"
    (step / "optimizer.safetensors").unlink()
    (step / "optimizer.json").unlink()
    (step / "optimizer.pt").write_bytes(pickle.dumps(Evil()))
    return resume_args(w, run), run


def banded_model(w, d: Path) -> Path:
    out = d / "banded"
    code, err = cli("train", "--dataset", w["data"], "--out", out, "--steps", "1", *TINY, "--attention-band", "2")
    assert code == 0, err
    return out


def transformers_model(d: Path, **settings) -> Path:
    from transformers import DecisionTransformerConfig, DecisionTransformerModel

    path = d / "hf"
    DecisionTransformerModel(DecisionTransformerConfig(state_dim=10, act_dim=2, hidden_size=16, n_layer=1,
                                                       **settings)).save_pretrained(path)
    return path


def changed_dataset(w, d):
    data = seqrl_dataset(w, d)
    code, err = cli("train", "--dataset", data, "--out", d / "r", "--steps", "1", *TINY)
    assert code == 0, err
    meta = json.loads((data / "metadata.json").read_text())
    (data / "metadata.json").write_text(json.dumps({**meta, "source": "edited"}))
    return ["train", "--dataset", data, "--out", d / "r", "--steps", "2", "--resume", *TINY], d / "r"


CASES: dict[str, tuple[Case, str]] = {
    # ---- data sources (data info)
    "missing hdf5": (lambda w, d: data_info(d / "none.hdf5"), "does not exist"),
    "garbage hdf5": (lambda w, d: data_info(garbage(d / "x.hdf5")), "cannot read"),
    "truncated hdf5": (lambda w, d: data_info(truncate(Path(shutil.copy(w["good_hdf5"], d / "t.hdf5")))),
                       "t.hdf5"),
    "hdf5 without rewards": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", rewards=None)),
                             "missing field(s) rewards"),
    "hdf5 field is a group": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", rewards="group")),
                              "field 'rewards' is a group"),
    "hdf5 rows differ": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", actions=np.zeros((4, 3), np.float32))),
                         "'actions' has 4 rows"),
    "hdf5 NaN observation": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", observations=np.full((6, 11), np.nan,
                                                                                                np.float32))),
                             "NaN or inf"),
    "hdf5 inf reward": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", rewards=np.full(6, np.inf, np.float32))),
                        "NaN or inf"),
    "hdf5 1-D observations": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", observations=np.zeros(6, np.float32))),
                              "seqrl takes a vector [obs_dim] or an image"),
    "hdf5 float images": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", observations=np.zeros((6, 36, 36),
                                                                                                np.float32))),
                          "holds images of per-step shape (36, 36) as float32; image observations must be uint8"),
    "hdf5 video observations": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", observations=np.zeros(
        (6, 2, 3, 36, 36), np.uint8))), "per-step shape (2, 3, 36, 36); seqrl takes a vector [obs_dim] or an image"),
    "tt on images": (lambda w, d: train(["--dataset", write_hdf5(d / "a.hdf5", observations=np.zeros(
        (6, 36, 36), np.uint8)), "--algo", "tt"], d), "--algo tt makes one token per observation dimension"),
    "linear encoder on images": (lambda w, d: train(["--dataset", write_hdf5(d / "a.hdf5", observations=np.zeros(
        (6, 36, 36), np.uint8)), "--encoder", "linear", *TINY], d), "--encoder linear takes vector observations"),
    "cnn on vectors": (lambda w, d: train_good(w, d, "--encoder", "nature_cnn"),
                       "--encoder nature_cnn needs image observations"),
    "unknown encoder": (lambda w, d: train_good(w, d, "--encoder", "resnet"), "--encoder must be one of"),
    "images too small for the cnn": (lambda w, d: train(["--dataset", write_hdf5(d / "a.hdf5", observations=np.zeros(
        (6, 20, 20), np.uint8)), *TINY], d), "too small for the Nature CNN"),
    "hdf5 zero rows": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", n=0, terminals=np.zeros(0, bool))),
                       "a.hdf5"),
    "hdf5 string rewards": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", rewards=np.array([b"x"] * 6))),
                            "field 'rewards' must be a numeric array"),
    "hdf5 scalar field": (lambda w, d: data_info(write_hdf5(d / "a.hdf5", terminals=np.float32(1))),
                          "field 'terminals' must be a numeric array"),
    "garbage parquet": (lambda w, d: data_info(garbage(d / "x.parquet")), "x.parquet"),
    "parquet missing column": (lambda w, d: data_info(hub_dataset(d, dones=None)), "missing column(s) dones"),
    "parquet empty episode": (lambda w, d: data_info(hub_dataset(d, observations=[], actions=[], rewards=[],
                                                                 dones=[])), "empty episode"),
    "parquet early done": (lambda w, d: data_info(hub_dataset(d, dones=[True, False, True])),
                           "'dones' is set before the last step"),
    "dataset dir without metadata": (lambda w, d: data_info((d / "ds").mkdir() or d / "ds"), "not a seqrl dataset"),
    "dataset metadata cut": (lambda w, d: data_info(truncate(seqrl_dataset(w, d) / "metadata.json").parent),
                             "metadata.json is corrupt"),
    "dataset metadata a list": (lambda w, d: data_info(write_last(seqrl_dataset(w, d) / "metadata.json", "[1]")
                                                       .parent), "metadata.json is corrupt"),
    "dataset episodes garbage": (lambda w, d: data_info(
        [garbage(p) for p in (seqrl_dataset(w, d) / "episodes").glob("*.arrow")] and d / "ds"), "ds"),
    "dataset episodes missing": (lambda w, d: data_info(
        shutil.rmtree(seqrl_dataset(w, d) / "episodes") or d / "ds"), "ds"),
    "unknown source": (lambda w, d: data_info("not-a-path-or-id"), "not-a-path-or-id"),
    "offline hub dataset": (lambda w, d: data_info("someone/some-dataset"), "someone/some-dataset"),
    "merge a missing source": (lambda w, d: (["data", "merge", w["data"], d / "none.hdf5", "--out", d / OUT],
                                             d / OUT), "does not exist"),
    # ---- train options
    "lr nan": (lambda w, d: train_good(w, d, "--lr", "nan"), "--lr"),
    "lr inf": (lambda w, d: train_good(w, d, "--lr", "inf"), "--lr"),
    "lr negative": (lambda w, d: train_good(w, d, "--lr", "-1"), "--lr must be > 0"),
    "steps zero": (lambda w, d: train_good(w, d, "--steps", "0"), "--steps must be > 0"),
    "steps text": (lambda w, d: train_good(w, d, "--steps", "ten"), "invalid int value"),
    "batch zero": (lambda w, d: train_good(w, d, "--batch-size", "0"), "--batch-size must be > 0"),
    "grad clip nan": (lambda w, d: train_good(w, d, "--grad-clip", "nan"), "--grad-clip"),
    "grad clip negative": (lambda w, d: train_good(w, d, "--grad-clip", "-1"), "--grad-clip must be >= 0"),
    "return scale nan": (lambda w, d: train_good(w, d, "--return-scale", "nan"), "--return-scale"),
    "return scale zero": (lambda w, d: train_good(w, d, "--return-scale", "0"), "--return-scale must be > 0"),
    "weight decay negative": (lambda w, d: train_good(w, d, "--weight-decay", "-0.1"), "--weight-decay"),
    "warmup negative": (lambda w, d: train_good(w, d, "--warmup-steps", "-1"), "--warmup-steps must be >= 0"),
    "dropout above 1": (lambda w, d: train_good(w, d, "--dropout", "1.5"), "--dropout must be in [0, 1)"),
    "dropout nan": (lambda w, d: train_good(w, d, "--dropout", "nan"), "--dropout"),
    "fp16 on cpu": (lambda w, d: train_good(w, d, "--mixed-precision", "fp16"), "fp16 needs a CUDA GPU"),
    "mixed precision int8": (lambda w, d: train_good(w, d, "--mixed-precision", "int8"), "--mixed-precision"),
    "betas above 1": (lambda w, d: train_good(w, d, "--betas", "1.5", "0.9"), "--betas must lie in [0, 1)"),
    "top percent zero": (lambda w, d: train_good(w, d, "--top-percent", "0"), "--top-percent"),
    "top percent 150": (lambda w, d: train_good(w, d, "--top-percent", "150"), "--top-percent"),
    "context zero": (lambda w, d: train_good(w, d, "--context-len", "0"), "--context-len"),
    "embed not a multiple of heads": (lambda w, d: train_good(w, d, "--n-head", "3"), "multiple of --n-head"),
    "band negative": (lambda w, d: train_good(w, d, "--attention-band", "-1"), "--attention-band"),
    "band beyond the window": (lambda w, d: train_good(w, d, "--attention-band", "10"), "--attention-band"),
    "unknown activation": (lambda w, d: train_good(w, d, "--activation", "gelu2"), "--activation"),
    "unknown algo": (lambda w, d: train(["--dataset", w["data"], "--algo", "ppo"], d), "unknown --algo 'ppo'"),
    "unknown tracker": (lambda w, d: train_good(w, d, "--log-with", "mlflow"), "--log-with"),
    "unknown schedule": (lambda w, d: train_good(w, d, "--schedule", "step"), "--schedule"),
    "ema of 1": (lambda w, d: train_good(w, d, "--ema", "1"), "--ema must lie in [0, 1)"),
    "val fraction of 1": (lambda w, d: train_good(w, d, "--val-fraction", "1"), "--val-fraction must lie in"),
    "unknown anchor": (lambda w, d: train_good(w, d, "--window-anchor", "middle"), "--window-anchor"),
    "checkpoint every zero": (lambda w, d: train_good(w, d, "--checkpoint-every", "0"), "--checkpoint-every"),
    "threads negative": (lambda w, d: train_good(w, d, "--threads", "-1"), "--threads"),
    "eval every negative": (lambda w, d: train_good(w, d, "--eval-every", "-1"), "--eval-every"),
    "unknown option": (lambda w, d: train_good(w, d, "--nope", "1"), "unrecognized arguments: --nope"),
    "tt zero bins": (lambda w, d: train(["--dataset", w["data"], "--algo", "tt", "--num-bins", "0"], d),
                     "--num-bins must be >= 1"),
    "tt zero discount": (lambda w, d: train(["--dataset", w["data"], "--algo", "tt", "--discount", "0"], d),
                         "--discount"),
    "tt cdf 1": (lambda w, d: train(["--dataset", w["data"], "--algo", "tt", "--cdf-act", "1"], d), "--cdf-act"),
    "tt window beyond context": (lambda w, d: train(["--dataset", w["data"], "--algo", "tt", "--plan-window", "20"],
                                                    d), "cannot exceed --context-len"),
    "tt unknown binning": (lambda w, d: train(["--dataset", w["data"], "--algo", "tt", "--discretization", "log"],
                                              d), "quantile or uniform"),
    "rvs-g goal dims out of range": (lambda w, d: train(["--dataset", w["data"], "--algo", "rvs-g", "--goal-dims",
                                                         "99"], d), "--goal-dims"),
    "rvs hidden zero": (lambda w, d: train(["--dataset", w["data"], "--algo", "rvs-r", "--hidden-dim", "0"], d),
                        "--hidden-dim"),
    "train on NaN data": (lambda w, d: train(["--dataset", write_hdf5(d / "hopper.hdf5", rewards=np.full(
        6, np.nan, np.float32))], d), "NaN or inf"),
    "train a missing dataset": (lambda w, d: train(["--dataset", d / "none.hdf5"], d), "does not exist"),
    # ---- eval
    "model missing": (lambda w, d: evaluate(w, d, model=d / "nothing"), "not found"),
    "model without weights": (lambda w, d: evaluate(w, d, model=(copy_model(w, d) / "model.safetensors").unlink()
                                                    or d / "model"), "not a saved seqrl model"),
    "weights garbage": (lambda w, d: evaluate(w, d, model=garbage(copy_model(w, d) / "model.safetensors").parent),
                        "model.safetensors is corrupt"),
    "weights truncated": (lambda w, d: evaluate(w, d, model=truncate(copy_model(w, d) / "model.safetensors")
                                                .parent), "model.safetensors is corrupt"),
    "config cut": (lambda w, d: evaluate(w, d, model=truncate(copy_model(w, d) / "config.json").parent),
                   "config.json is corrupt"),
    "config unknown algo": (lambda w, d: evaluate(w, d, model=write_last(copy_model(w, d) / "config.json", json.dumps(
        {**json.loads((w["run"] / "config.json").read_text()), "algo": "ppo"})).parent), "algo 'ppo' is none of"),
    "config a list": (lambda w, d: evaluate(w, d, model=write_last(copy_model(w, d) / "config.json", "[]").parent),
                      "config.json is corrupt"),
    "config without data": (lambda w, d: evaluate(w, d, model=write_last(copy_model(w, d) / "config.json", json.dumps(
        {"algo": "dt", "model": {}})).parent), "not a valid seqrl model config"),
    "env of other dims": (lambda w, d: evaluate(w, d, "--env", "Walker2d-v5"), "Walker2d-v5 does not fit"),
    "discrete env": (lambda w, d: evaluate(w, d, "--env", "CartPole-v1"), "actions are discrete"),
    "target nan": (lambda w, d: evaluate(w, d, "--target", "nan"), "--target"),
    "seed negative": (lambda w, d: evaluate(w, d, "--seed", "-1"), "seeds must be >= 0"),
    "eval threads negative": (lambda w, d: evaluate(w, d, "--threads", "-1"), "--threads must be >= 0"),
    "max steps zero": (lambda w, d: evaluate(w, d, "--max-episode-steps", "0"), "--max-episode-steps must be >= 1"),
    "max steps negative": (lambda w, d: evaluate(w, d, "--max-episode-steps", "-1"), "--max-episode-steps"),
    "episodes zero": (lambda w, d: evaluate(w, d, "--episodes", "0"), "--episodes and --num-envs must be > 0"),
    "num envs zero": (lambda w, d: evaluate(w, d, "--num-envs", "0"), "--episodes and --num-envs must be > 0"),
    "env kwargs not json": (lambda w, d: evaluate(w, d, "--env-kwargs", "{bad"), "not valid JSON"),
    "env kwargs a list": (lambda w, d: evaluate(w, d, "--env-kwargs", "[1]"), "must be a JSON object"),
    "unknown env": (lambda w, d: evaluate(w, d, "--env", "NoSuchEnv-v0"), "cannot make env"),
    "bad env kwargs": (lambda w, d: evaluate(w, d, "--env-kwargs", '{"no_such_kwarg": 1}'), "--env-kwargs"),
    "json is a directory": (lambda w, d: (["eval", copy_model(w, d), "--episodes", "1", "--json",
                                           (d / OUT).mkdir() or d / OUT], d / OUT / "x"), "it is a directory"),
    "planner option on a DT": (lambda w, d: evaluate(w, d, "--beam-width", "3"), "does not apply to a dt model"),
    "save-eval with a slash": (lambda w, d: evaluate(w, d, "--save-eval", "a/b"), "--save-eval takes a plain name"),
    "normalized target without references": (lambda w, d: evaluate(w, d, "--target-normalized", "50"),
                                             "--target-normalized needs reference returns"),
    "transformers model without statistics": (lambda w, d: evaluate(w, d, model=transformers_model(d)),
                                              "pass --return-scale, --context-len, --dataset"),
    "transformers model without return scale": (lambda w, d: evaluate(w, d, "--dataset", w["data"], "--context-len",
                                                                      "4", model=transformers_model(d)),
                                                "pass --return-scale"),
    "transformers model without tanh": (lambda w, d: evaluate(w, d, "--dataset", w["data"], "--context-len", "4",
                                                              "--return-scale", "1",
                                                              model=transformers_model(d, action_tanh=False)),
                                        "action_tanh=False"),
    "transformers options on a seqrl model": (lambda w, d: evaluate(w, d, "--return-scale", "1000"),
                                              "--return-scale apply only to models saved by transformers"),
    "transformers model as a pickle": (lambda w, d: evaluate(w, d, model=(lambda p: (
        (p / "model.safetensors").rename(p / "pytorch_model.bin"), p)[1])(transformers_model(d))),
        "pytorch_model.bin, a pickle"),
    "export a banded DT": (lambda w, d: (["export", "hf", banded_model(w, d), d / OUT], d / OUT), "attention-band"),
    "export over an existing directory": (lambda w, d: (["export", "hf", copy_model(w, d), w["data"]], None),
                                          "already exists"),
    "data push of a missing source": (lambda w, d: (["data", "push", d / "no.hdf5", "--repo-id", "u/d", "--dry-run",
                                                     d / OUT], d / OUT), "does not exist"),
    "minari export without final observations": (lambda w, d: (["data", "export", write_hdf5(d / "hopper.hdf5"),
                                                                "--format", "minari", "--dataset-id",
                                                                "seqrltest/a/b-v0"], None), "no final observation"),
    "minari id not downloaded": (lambda w, d: data_info("seqrltest/none/nothing-v0"), "is not downloaded here"),
    # ---- sweep
    "sweep without targets": (lambda w, d: sweep(w, d), "exactly one of --targets or --target-range"),
    "sweep range of one": (lambda w, d: sweep(w, d, "--target-range", "0", "1", "1"), "integer >= 2"),
    "sweep range fraction": (lambda w, d: sweep(w, d, "--target-range", "0", "1", "2.5"), "integer >= 2"),
    "sweep seed negative": (lambda w, d: sweep(w, d, "--targets", "1", "--seeds", "-1"), "seeds must be >= 0"),
    "sweep target nan": (lambda w, d: sweep(w, d, "--targets", "nan"), "--targets"),
    # ---- collect
    "collect without env": (lambda w, d: collect(d=d), "--env is required"),
    "collect noise text": (lambda w, d: collect("--env", "Reacher-v5", "--policy", "expert:abc", d=d),
                           "needs a number"),
    "collect noise negative": (lambda w, d: collect("--env", "Reacher-v5", "--policy", "expert:-1", d=d), ">= 0"),
    "collect noise nan": (lambda w, d: collect("--env", "seqrl/PixelDot-v0", "--policy", "expert:nan", d=d),
                          "expert:NOISE_STD must be >= 0"),
    "pixel frame stack 0": (lambda w, d: collect("--env", "seqrl/PixelDot-v0", "--env-kwargs", '{"frame_stack": 0}',
                                                 d=d), "--env-kwargs frame_stack must be an integer >= 1; got 0"),
    "pixel frame stack 2.5": (lambda w, d: collect("--env", "seqrl/CarRacing-v0", "--env-kwargs",
                                                   '{"frame_stack": 2.5}', d=d), "frame_stack must be an integer"),
    "atari screen size 0": (lambda w, d: collect("--env", "seqrl/Breakout-v0", "--env-kwargs", '{"screen_size": 0}',
                                                 d=d), "--env-kwargs screen_size must be an integer >= 1; got 0"),
    "atari sticky nan": (lambda w, d: collect("--env", "seqrl/Breakout-v0", "--env-kwargs",
                                              '{"repeat_action_probability": NaN}', d=d),
                         "repeat_action_probability must be in [0, 1]"),
    "collect unknown policy": (lambda w, d: collect("--env", "Reacher-v5", "--policy", "magic", d=d),
                               "unknown --policy"),
    "collect zero episodes": (lambda w, d: collect("--env", "Reacher-v5", "--episodes", "0", d=d), "--episodes"),
    "collect zero envs": (lambda w, d: collect("--env", "Reacher-v5", "--num-envs", "0", d=d), "--num-envs"),
    "collect seed negative": (lambda w, d: collect("--env", "Reacher-v5", "--seed", "-1", d=d), "seeds must be"),
    "collect zero steps": (lambda w, d: collect("--env", "Reacher-v5", "--max-episode-steps", "0", d=d),
                           "--max-episode-steps"),
    "collect into an existing path": (lambda w, d: (["collect", "--env", "Reacher-v5", "--episodes", "1", "--out",
                                                     w["data"]], None), "already exists"),
    "collect from a missing model": (lambda w, d: collect("--env", "Reacher-v5", "--policy", f"model:{d}/none", d=d),
                                     "not found"),
    "collect with no expert": (lambda w, d: collect("--env", "CartPole-v1", "--policy", "expert", d=d),
                               "no scripted expert"),
    "collect gain zero": (lambda w, d: collect("--env", "Reacher-v5", "--policy", "expert", "--expert-gain", "0",
                                               d=d), "--expert-gain"),
    # ---- diagnose
    "diagnose without env": (lambda w, d: (["diagnose", "--out", d / OUT], d / OUT), "--env is required"),
    "diagnose unknown fix": (lambda w, d: (["diagnose", "--env", "seqrl/Gamble-v0", "--relabel", "magic", "--out",
                                            d / OUT], d / OUT), "--relabel takes"),
    "diagnose bad arms": (lambda w, d: (["diagnose", "--env", "seqrl/Gamble-v0", "--env-kwargs",
                                         '{"arms": [[[0.5, 1]]]}', "--out", d / OUT], d / OUT), "sum to 1"),
    "diagnose missing data": (lambda w, d: (["diagnose", "--env", "seqrl/Gamble-v0", "--dataset", d / "no.hdf5",
                                             "--out", d / OUT], d / OUT), "does not exist"),
    # ---- push --dry-run
    "push a missing model": (lambda w, d: (["push", d / "none", "--repo-id", "u/m", "--dry-run", d / OUT], d / OUT),
                             "not found"),
    "push an unknown evaluation": (lambda w, d: (["push", copy_model(w, d), "--repo-id", "u/m", "--eval", "nope",
                                                  "--dry-run", d / OUT], d / OUT), "nope.json does not exist"),
    "push a corrupt config": (lambda w, d: (["push", truncate(copy_model(w, d) / "config.json").parent, "--repo-id",
                                             "u/m", "--dry-run", d / OUT], d / OUT), "config.json is corrupt"),
    "push a corrupt evaluation": (lambda w, d: (["push", garbage(copy_model(w, d) / "evals" / "x.json").parent
                                                 .parent, "--repo-id", "u/m", "--dry-run", d / OUT], d / OUT),
                                  "x.json is corrupt"),
    # ---- resume
    "resume with state.json cut": (lambda w, d: corrupt_run(w, d, "state.json", truncate), "state.json is corrupt"),
    "resume with rng garbage": (lambda w, d: corrupt_run(w, d, "rng-0.safetensors", garbage),
                                "rng-0.safetensors is corrupt"),
    "resume with optimizer tensors cut": (lambda w, d: corrupt_run(w, d, "optimizer.safetensors", truncate),
                                          "optimizer.safetensors is corrupt"),
    "resume with optimizer settings cut": (lambda w, d: corrupt_run(w, d, "optimizer.json", truncate),
                                           "optimizer.json is corrupt"),
    "resume with checkpoint weights garbage": (lambda w, d: corrupt_run(w, d, "model.safetensors", garbage),
                                               "model.safetensors is corrupt"),
    "resume with a pickle payload": (legacy_optimizer, "optimizer.pt is not trusted"),
    "resume with metrics torn mid-file": (lambda w, d: (lambda run: (resume_args(w, run), run))(
        write_last(copy_run(w, d) / "metrics.jsonl", '{"step": 1, "lo\n{"step": 2}\n').parent),
        "metrics.jsonl is corrupt at line 1"),
    "resume with another lr": (lambda w, d: (resume_args(w, copy_run(w, d)) + ["--lr", "0.5"], d / "run"),
                               "--lr 0.0001 -> 0.5"),
    "resume on changed data": (changed_dataset, "differs from the data"),
}


def test_the_table_is_large():
    assert len(CASES) >= 80


@pytest.mark.parametrize("name", list(CASES))
def test_malformed_input_is_one_line(name, world, tmp_path):
    build, expected = CASES[name]
    argv, out = build(world, tmp_path)
    before = files_under(out) if out is not None else set()
    code, err = cli(*argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code != 0, f"{name}: accepted ({err!r})"
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"{name}: {len(lines)} lines on stderr:\n{err}"
    assert expected in lines[0], f"{name}: {lines[0]!r} does not say {expected!r}"
    if out is not None:
        assert files_under(out) == before, f"{name}: wrote {sorted(files_under(out) - before)}"
