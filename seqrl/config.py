"""Typed configs shared by the CLI, train.py and eval.py, and the dataclass -> argparse bridge.

Each field's docstring (the string literal right under it) is its help text. Configs are never
mutated at run time: values derived from data (dimensions, normalization statistics) live in
`seqrl.data.spec.DataSpec` and the model's saved config instead.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import math
import textwrap
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from seqrl.errors import SeqrlError


@dataclass(frozen=True)
class TrainConfig:
    """Options of one training run (`seqrl train`)."""

    dataset: str = ""
    """Training data: a seqrl dataset directory, a D4RL .hdf5 file, a Parquet file in the Hub DT schema, a local
    Minari dataset id, or a Hub dataset id (REPO[:CONFIG])."""
    out: str = "models/run"
    """Output directory: resolved config, model (config.json + model.safetensors), checkpoints, logs."""
    algo: str = "dt"
    """Which head to train (see `seqrl.heads`)."""
    steps: int = 10_000
    """Number of optimizer steps."""
    seed: int = 0
    """Seed of model initialisation, dropout and window sampling."""
    resume: bool = False
    """Continue from the newest complete checkpoint in OUT/checkpoints (starts fresh if there is none)."""
    batch_size: int = 64
    """Windows per optimizer step on each process (before gradient accumulation)."""
    grad_accum: int = 1
    """Micro-batches accumulated per optimizer step."""
    lr: float = 1e-4
    """Peak learning rate of AdamW."""
    weight_decay: float = 1e-4
    """AdamW weight decay, applied to matrices and embeddings only (not to biases or LayerNorm)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    warmup_steps: int = 10_000
    """Linear learning-rate warmup from 0 to --lr over this many steps."""
    schedule: str = "constant"
    """Learning rate after warmup: constant (DT paper), cosine (decays to 10%% of --lr at --steps) or linear
    (decays to 0 at --steps)."""
    grad_clip: float = 0.25
    """Clip the global gradient norm to this value (0 disables)."""
    mixed_precision: str = "no"
    """Accelerate mixed precision: no, bf16 or fp16."""
    checkpoint_every: int = 1000
    """Write a resumable checkpoint every N steps (and at the end)."""
    keep_checkpoints: int = 2
    """How many of the newest checkpoints to keep."""
    eval_every: int = 0
    """Evaluate in the env every N steps during training (0: never)."""
    eval_episodes: int = 5
    """Episodes per periodic evaluation."""
    eval_target: Optional[float] = None
    """Target return of periodic evaluations (default: the best return in the data)."""
    log_every: int = 100
    """Log loss, learning rate and steps/s every N steps."""
    log_with: str = "none"
    """Experiment tracker: none, wandb (offline unless WANDB_MODE is set; its run is kept under OUT/wandb) or
    tensorboard (OUT/<project>)."""
    project: str = "seqrl"
    """Tracker project name."""
    run_name: Optional[str] = None
    """Tracker run name (default: the name of OUT)."""
    env: Optional[str] = None
    """Gymnasium env id of the data, if the dataset does not record it."""
    window_anchor: str = "start"
    """Training windows: start (a uniformly drawn step starts the window, which is cut at the episode end and
    left-padded: the sampling of the DT paper's code, CORL and the HF blog) or end (the drawn step ends the window,
    which reaches back K steps, left-padded at episode starts)."""
    ema: float = 0.0
    """Keep an exponential moving average of the weights with this decay per step (e.g. 0.999): the average
    is what periodic evaluations see and what is saved; training continues on the raw weights (0: none)."""
    val_fraction: float = 0.0
    """Hold out this fraction of the episodes (at least one) and log the loss on them (val/loss, val/...)
    with every log line: a sign of overfitting without rollouts (0: train on every episode)."""
    top_percent: float = 100.0
    """Train only on the best X%% of episodes by return (filtered BC with --algo bc: 10, 25, 40; 100 = all)."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""


@dataclass(frozen=True)
class RolloutConfig:
    """Options shared by `seqrl eval` and `seqrl sweep`."""

    model: str = ""
    """A saved model directory or a Hub repo id."""
    env: Optional[str] = None
    """Gymnasium env id (default: the env the model was trained for)."""
    env_kwargs: str = "{}"
    """JSON object of keyword arguments for gymnasium.make."""
    episodes: int = 10
    """Episodes per target (and seed)."""
    num_envs: int = 10
    """Environments stepped together, with one batched forward pass per step."""
    max_episode_steps: Optional[int] = None
    """Override the env's time limit."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    revision: Optional[str] = None
    """Hub revision (branch, tag or commit) of a MODEL given as a repo id."""
    dataset: Optional[str] = None
    """transformers models: the data it was trained on, for its state mean/std (computed as seqrl training does),
    env id and return range."""
    state_mean: Optional[str] = None
    """transformers models: a file of the state mean (a JSON list, or numbers separated by spaces), instead of
    --dataset."""
    state_std: Optional[str] = None
    """transformers models: a file of the state standard deviation, with --state-mean."""
    return_scale: Optional[float] = None
    """transformers models: the return-to-go divisor it was trained with (the HF blog's gym models: 1000)."""
    context_len: Optional[int] = None
    """transformers models: K, the timesteps per window it was trained with (the HF blog: 20)."""


@dataclass(frozen=True)
class EvalConfig(RolloutConfig):
    """Options of `seqrl eval`."""

    target: list[float] = field(default_factory=list)
    """Target return (raw reward units); repeat for a small return-conditioning sweep. Default: the best return in
    the training data."""
    target_normalized: list[float] = field(default_factory=list)
    """Target as a normalized score (0 = random, 100 = expert reference return); repeatable."""
    seed: int = 0
    """Episode i is reset with seed + i, so results do not depend on --num-envs."""
    json: Optional[str] = None
    """Write the results (one object per target) to this JSON file."""
    save_eval: Optional[str] = None
    """Also keep the results as MODEL/evals/NAME.json (a local model), where `seqrl push` finds them for the
    model card; nothing is written into the model directory otherwise."""
    video: Optional[str] = None
    """Record the first episode of each target as MP4 into this directory (needs a renderer)."""


@dataclass(frozen=True)
class CollectConfig:
    """Options of `seqrl collect`."""

    env: str = ""
    """Gymnasium env id to collect in."""
    policy: str = "random"
    """Behaviour policy: random, expert, expert:NOISE_STD (Gaussian action noise, clipped) or model:DIR."""
    episodes: int = 100
    """Number of episodes."""
    out: str = ""
    """Output dataset directory (default: data/ENV-POLICY)."""
    env_kwargs: str = "{}"
    """JSON object of keyword arguments for gymnasium.make."""
    seed: int = 0
    """Episode i is reset with seed + i; the policy's noise is seeded from it too."""
    num_envs: int = 8
    """Environments stepped together."""
    target: Optional[float] = None
    """Target return for a model:DIR policy (default: the best return in its training data)."""
    max_episode_steps: Optional[int] = None
    """Override the env's time limit."""
    expert_gain: float = 1.0
    """Scale the scripted expert's proportional gain (> 1 over-drives the joints: a deterministic lower-return
    controller, like an early checkpoint)."""


@dataclass(frozen=True)
class SweepConfig(RolloutConfig):
    """Options of `seqrl sweep`: achieved vs commanded return."""

    targets: list[float] = field(default_factory=list, metadata={"nargs": "+"})
    """Commanded returns, e.g. --targets 500 1000 2000."""
    target_range: list[float] = field(default_factory=list, metadata={"nargs": 3})
    """LO HI N: N evenly spaced targets from LO to HI (instead of --targets)."""
    seeds: list[int] = field(default_factory=lambda: [0], metadata={"nargs": "+"})
    """Evaluation seeds; each seed runs --episodes episodes per target."""
    out: str = ""
    """Output directory for sweep.csv, sweep.json and sweep.png (default: MODEL/sweep)."""


@dataclass(frozen=True)
class DiagnoseConfig:
    """Options of `seqrl diagnose`."""

    env: str = ""
    """Gymnasium env id to diagnose (e.g. seqrl/Gamble-v0, seqrl/Gridworld-v0)."""
    env_kwargs: str = "{}"
    """JSON object of keyword arguments for gymnasium.make."""
    dataset: Optional[str] = None
    """Data to diagnose (default: collect random-policy episodes)."""
    model: Optional[str] = None
    """A trained return-conditioned model to diagnose (default: train a DT on the data)."""
    relabel: str = "esper,expected"
    """Comma-separated fixes to train and compare with the naive model: esper, expected (or none)."""
    collect_episodes: int = 2000
    """Random-policy episodes to collect when no --dataset is given."""
    steps: int = 600
    """Training steps of each DT."""
    targets: list[float] = field(default_factory=list, metadata={"nargs": "+"})
    """Commanded targets (default: 7 evenly spaced over the data's return range)."""
    episodes: int = 200
    """Evaluation episodes per target."""
    horizon: Optional[int] = None
    """Horizon of the oracle where the env has no time limit."""
    seed: int = 0
    """Seed of collection, training and evaluation."""
    out: str = "models/diagnose"
    """Output directory: report.json, report.md, calibration.png, and the trained models."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""


# ---------------------------------------------------------------- dataclass -> argparse


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (and of its dataclass bases), read from the source."""
    docs: dict[str, str] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        docs.update(_own_field_docs(klass))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:]):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad option as one line (`seqrl train: error: ...`) and exits 2."""

    def error(self, message: str) -> typing.NoReturn:  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message}\n")


def finite_float(text: str) -> float:
    """argparse type for float options: NaN and infinity are refused (no seqrl option takes them)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


finite_float.__name__ = "finite float"  # argparse names the type in its error: "invalid finite float value"


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, positional: tuple[str, ...] = (),
                       exclude: tuple[str, ...] = (), defaults: Optional[dict[str, Any]] = None,
                       overrides: bool = False) -> None:
    """Add one --option per field of `cls` (fields in `positional` become positionals; `exclude` are skipped;
    `defaults` override the dataclass defaults). overrides=True: every option defaults to None, meaning
    "the saved model's setting" (read back with `given_options`)."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        default = None if overrides else (defaults or {}).get(f.name, default)
        shown = " (default: the model's setting)" if overrides else (
            "" if default in (None, "", [], ()) else f" (default: {default})")
        kwargs: dict[str, Any] = {"help": docs.get(f.name, "") + shown, "dest": f.name}
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin is typing.Union and type(None) in args:  # Optional[X]
            tp = next(a for a in args if a is not type(None))
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin is list and f.metadata.get("nargs"):
            kwargs.update(type=arg_type(args[0]), nargs=f.metadata["nargs"])
        elif origin is list:
            kwargs.update(type=arg_type(args[0]), action="append")
        elif origin is tuple:
            kwargs.update(type=arg_type(args[0]), nargs=len(args), metavar=tuple(f.name.upper() for _ in args))
        else:
            kwargs["type"] = arg_type(tp)
        name = f.name.replace("_", "-")
        if f.name in positional:
            kwargs.pop("dest")
            parser.add_argument(f.name, **kwargs)
        else:
            parser.add_argument(f"--{name}", default=None, **kwargs)
        parser.set_defaults(**{f"_default_{f.name}": default})


def arg_type(tp: type) -> Any:
    return finite_float if tp is float else tp


def config_from_args(cls: type, ns: argparse.Namespace, exclude: tuple[str, ...] = ()) -> Any:
    """Build `cls` from parsed args; options left out keep their default; `exclude`d fields keep the class default."""
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        v = getattr(ns, f.name, None)
        if v is None:
            v = getattr(ns, f"_default_{f.name}")
        if isinstance(v, list) and typing.get_origin(typing.get_type_hints(cls)[f.name]) is tuple:
            v = tuple(v)
        values[f.name] = v
    return cls(**values)


def given_options(classes: list[type], ns: argparse.Namespace) -> dict[str, Any]:
    """The fields of `classes` given on the command line (added with overrides=True): name -> value."""
    names = {f.name for cls in classes for f in dataclasses.fields(cls)}
    return {name: getattr(ns, name) for name in names if getattr(ns, name, None) is not None}


def parse_json_object(text: str, what: str) -> dict[str, Any]:
    """Parse a JSON object given on the command line, with a one-line error naming `what`."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise SeqrlError(f"{what} is not valid JSON: {e}") from None
    if not isinstance(value, dict):
        raise SeqrlError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


def to_jsonable(cfg: Any) -> dict[str, Any]:
    """A dataclass config as a JSON-ready dict."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def check_choice(value: str, choices: tuple[str, ...], option: str) -> None:
    """One-line error for a value outside its allowed set."""
    if value not in choices:
        raise SeqrlError(f"{option} must be one of {', '.join(choices)}; got {value!r}")


def check_positive(value: float, option: str, allow_zero: bool = False) -> None:
    """One-line error for a count or rate that must be > 0 (or >= 0); NaN and infinity are refused too."""
    if not math.isfinite(value):
        raise SeqrlError(f"{option} must be a finite number; got {value}")
    if value < 0 or (value == 0 and not allow_zero):
        raise SeqrlError(f"{option} must be {'>= 0' if allow_zero else '> 0'}; got {value}")


def check_finite_fields(cfg: Any) -> None:
    """One-line error naming the first float field (or float in a list/tuple field) that is NaN or infinite."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise SeqrlError(f"--{f.name.replace('_', '-')} must be finite; got {value}")


def check_backbone(embed_dim: int, n_head: int, dropout: float) -> None:
    """One-line errors for the GPT-2 settings every transformer head shares."""
    if embed_dim < 1 or n_head < 1 or embed_dim % n_head:
        raise SeqrlError(f"--embed-dim ({embed_dim}) must be a positive multiple of --n-head ({n_head})")
    if not 0 <= dropout < 1:
        raise SeqrlError(f"--dropout must be in [0, 1); got {dropout}")


ENCODERS = ("auto", "linear", "nature_cnn")  # observation encoders (seqrl.models.encoders); auto: by the data
