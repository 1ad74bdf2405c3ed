"""fit(): the one trainer for every head, over accelerate.Accelerator.

setup() builds the run (data pipeline from the head's `data_needs()`, model, `prepare()`, optimizer,
sampler, resume); train_step() is one optimizer step; after each step the periodic hooks log,
evaluate and checkpoint.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from seqrl.config import TrainConfig, check_choice, check_finite_fields, check_positive, to_jsonable
from seqrl.data.episodes import Episodes
from seqrl.data.importers import load_source
from seqrl.data.spec import DataSpec
from seqrl.data.targets import top_percent_episodes
from seqrl.data.windows import FlatEpisodes, WindowSampler
from seqrl.errors import SeqrlError
from seqrl.evaluation.evaluate import evaluate
from seqrl.files import write_atomic
from seqrl.heads import get_head
from seqrl.hub import save_pretrained
from seqrl.training.checkpoints import (
    CHECKPOINT_DIR,
    checkpoints,
    clean_leftovers,
    dataset_fingerprint,
    load_checkpoint,
    save_checkpoint,
)
from seqrl.training.optim import EMA, evaluated_weights, lr_factor, param_groups

METRICS_FILE = "metrics.jsonl"
TRACKERS = ("none", "wandb", "tensorboard")  # each tracker is the package of its name
SAMPLER_SEED_STRIDE = 7919  # sampler seed = seed * stride + process index: one stream per (seed, process)
PERIODIC_EVAL_SEED = 10_000  # periodic evaluations reset episode i with this + i, apart from `seqrl eval`'s seeds
VAL_SEED_OFFSET = 104_729  # held-out episodes and their windows are drawn with seed + this, apart from training's
VAL_BATCHES = 4  # fixed held-out batches the validation loss averages over


def split_validation(data: Episodes, fraction: float, seed: int) -> tuple[Episodes, Optional[Episodes]]:
    """(training episodes, held-out episodes): `fraction` of the episodes (at least one, leaving one to train
    on) drawn with `seed`; (data, None) for fraction 0."""
    if fraction <= 0:
        return data, None
    if len(data) < 2:
        raise SeqrlError("--val-fraction needs at least 2 episodes")
    n = min(len(data) - 1, max(1, round(fraction * len(data))))
    held = set(np.random.default_rng(seed + VAL_SEED_OFFSET).choice(len(data), n, replace=False).tolist())
    pick = lambda keep: Episodes([e for i, e in enumerate(data.episodes) if (i in held) != keep],  # noqa: E731
                                 data.metadata)
    return pick(True), pick(False)


def top_percent_weights(data: Episodes, percent: float) -> Optional[torch.Tensor]:
    """Per-step sampling weights keeping only the best `percent`% episodes (None: all, uniform).  -> [N]"""
    if percent >= 100:
        return None
    keep = np.zeros(len(data), dtype=np.float32)
    keep[top_percent_episodes(data.returns, percent)] = 1.0
    return torch.from_numpy(np.repeat(keep, data.lengths))


def check_train_config(cfg: TrainConfig) -> None:
    """One-line errors for options that cannot work."""
    check_positive(cfg.steps, "--steps")
    check_positive(cfg.batch_size, "--batch-size")
    check_positive(cfg.grad_accum, "--grad-accum")
    check_positive(cfg.lr, "--lr")
    check_positive(cfg.weight_decay, "--weight-decay", allow_zero=True)
    check_positive(cfg.warmup_steps, "--warmup-steps", allow_zero=True)
    check_positive(cfg.grad_clip, "--grad-clip", allow_zero=True)
    check_positive(cfg.checkpoint_every, "--checkpoint-every")
    check_positive(cfg.keep_checkpoints, "--keep-checkpoints")
    check_positive(cfg.eval_every, "--eval-every", allow_zero=True)
    check_positive(cfg.eval_episodes, "--eval-episodes")
    check_positive(cfg.log_every, "--log-every")
    check_positive(cfg.threads, "--threads", allow_zero=True)
    if not 0 < cfg.top_percent <= 100:
        raise SeqrlError(f"--top-percent must be in (0, 100]; got {cfg.top_percent}")
    check_choice(cfg.schedule, ("constant", "cosine", "linear"), "--schedule")
    if not 0 <= cfg.ema < 1:
        raise SeqrlError(f"--ema must lie in [0, 1) (0: no average); got {cfg.ema}")
    if not 0 <= cfg.val_fraction < 1:
        raise SeqrlError(f"--val-fraction must lie in [0, 1); got {cfg.val_fraction}")
    check_choice(cfg.mixed_precision, ("no", "bf16", "fp16"), "--mixed-precision")
    check_choice(cfg.log_with, TRACKERS, "--log-with")
    if cfg.log_with != "none" and importlib.util.find_spec(cfg.log_with) is None:
        raise SeqrlError(f"--log-with {cfg.log_with} needs the {cfg.log_with} package: pip install {cfg.log_with}")
    check_choice(cfg.window_anchor, ("end", "start"), "--window-anchor")
    if not 0 <= cfg.betas[0] < 1 or not 0 <= cfg.betas[1] < 1:
        raise SeqrlError(f"--betas must lie in [0, 1); got {cfg.betas}")
    check_finite_fields(cfg)
    if cfg.mixed_precision == "fp16" and not torch.cuda.is_available():
        raise SeqrlError("--mixed-precision fp16 needs a CUDA GPU (autocast on the CPU runs bf16); use bf16 or no")


def make_accelerator(cfg: TrainConfig, out: Path) -> Any:
    """The run's Accelerator. Accelerate keeps its state in a process-wide singleton that refuses a second
    mixed-precision setting, and has no public reset; a second fit() in one process (diagnose, tests) clears
    it with AcceleratorState._reset_state(), which keeps the process group. The one private call in seqrl."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state()
    return Accelerator(mixed_precision=cfg.mixed_precision, gradient_accumulation_steps=cfg.grad_accum,
                       log_with=None if cfg.log_with == "none" else cfg.log_with, project_dir=str(out))


@dataclass
class Run:
    """Everything one training run holds between steps."""

    cfg: TrainConfig
    model_cfg: Any
    spec: DataSpec
    out: Path
    accelerator: Any
    model: Any  # the HeadModel, as prepared by Accelerate
    optimizer: Any
    scheduler: Any
    sampler: WindowSampler
    training_dict: dict[str, Any]  # the resolved TrainConfig as saved in config.json and checkpoints
    ema: Optional[EMA] = None  # --ema: the average that is evaluated and saved
    val_batches: list = field(default_factory=list)  # --val-fraction: fixed batches of held-out windows
    fingerprint: Optional[str] = None  # the dataset's, written into every checkpoint (None: not a local path)

    def evaluated(self) -> Any:
        """The unwrapped model as evaluated and saved: with the EMA's weights in place, if there is one."""
        return evaluated_weights(self.accelerator.unwrap_model(self.model), self.ema)

    @property
    def main(self) -> bool:
        return self.accelerator.is_main_process

    @property
    def tracking(self) -> bool:
        return self.cfg.log_with != "none"


@dataclass
class LogWindow:
    """Loss and head metrics summed over the steps since the last log line."""

    loss: float = 0.0
    metrics: dict[str, float] = field(default_factory=dict)
    n: int = 0
    t0: float = field(default_factory=time.perf_counter)

    def add(self, loss: float, metrics: dict[str, float]) -> None:
        self.loss += loss
        for k, v in metrics.items():
            self.metrics[k] = self.metrics.get(k, 0.0) + v
        self.n += 1

    def means(self, grad_accum: int, lr: float) -> dict[str, float]:
        elapsed = time.perf_counter() - self.t0
        return {"loss": self.loss / self.n, **{k: v / self.n for k, v in self.metrics.items()}, "lr": lr,
                "steps_per_s": self.n / grad_accum / elapsed}


def setup(cfg: TrainConfig, model_cfg: Any, data: Optional[Episodes] = None) -> tuple[Run, int]:
    """Check options, load data, build model/optimizer/sampler, resume; -> (run, first step to run)."""
    check_train_config(cfg)
    head = get_head(cfg.algo)
    if not isinstance(model_cfg, head.config_cls):
        raise SeqrlError(f"--algo {cfg.algo} needs a {head.config_cls.__name__}")
    check_finite_fields(model_cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    clean_leftovers(out)
    existing = checkpoints(out)
    if existing and not cfg.resume:
        raise SeqrlError(f"{out} already holds a run (checkpoint {existing[-1].name}); pass --resume or a new --out")
    data = data if data is not None else load_source(cfg.dataset, cfg.env)
    data, held_out = split_validation(data, cfg.val_fraction, cfg.seed)
    spec = DataSpec.from_episodes(data, cfg.dataset)
    if cfg.log_with == "wandb":
        os.environ.setdefault("WANDB_MODE", "offline")
    accelerator = make_accelerator(cfg, out)

    needs = model_cfg.data_needs()
    flat = FlatEpisodes(data, discount=needs.discount, termination_penalty=needs.termination_penalty)
    torch.manual_seed(cfg.seed)
    model = head.model_cls(model_cfg, spec)
    model.prepare(flat)
    torch.manual_seed(cfg.seed + accelerator.process_index)  # dropout differs across processes
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg))
    model, optimizer = accelerator.prepare(model, optimizer)
    sampler = WindowSampler(flat, needs.context_len, cfg.batch_size,
                            seed=cfg.seed * SAMPLER_SEED_STRIDE + accelerator.process_index,
                            weights=top_percent_weights(data, cfg.top_percent),
                            hindsight_goals=needs.hindsight_goals, anchor=cfg.window_anchor)
    run = Run(cfg, model_cfg, spec, out, accelerator, model, optimizer, scheduler, sampler,
              to_jsonable(replace(cfg, resume=False)), fingerprint=dataset_fingerprint(cfg.dataset))
    if cfg.ema:
        run.ema = EMA(accelerator.unwrap_model(model), cfg.ema)
    if held_out is not None:
        held = FlatEpisodes(held_out, discount=needs.discount, termination_penalty=needs.termination_penalty)
        val = WindowSampler(held, needs.context_len, cfg.batch_size, seed=cfg.seed + VAL_SEED_OFFSET,
                            hindsight_goals=needs.hindsight_goals, anchor=cfg.window_anchor)
        run.val_batches = [val.sample() for _ in range(VAL_BATCHES)]

    start = 0
    if cfg.resume and existing:
        start = load_checkpoint(existing[-1], accelerator, model, optimizer, scheduler, sampler, run.training_dict,
                                model_cfg, run.ema, run.fingerprint)
        if run.main:
            print(f"resumed from {existing[-1]} (step {start})")
    elif cfg.resume and run.main:
        print(f"no checkpoint in {out / CHECKPOINT_DIR}; starting from step 0")
    if run.main:
        out.mkdir(parents=True, exist_ok=True)
        with run.evaluated() as evaluated:
            save_pretrained(evaluated, out, {**run.training_dict, "trained_steps": start})
        _truncate_metrics(out / METRICS_FILE, start)
    if cfg.warmup_steps > cfg.steps and run.main:
        print(f"warning: --warmup-steps {cfg.warmup_steps} exceeds --steps {cfg.steps}: the learning rate never "
              f"reaches --lr (it ends at {cfg.steps / cfg.warmup_steps:.2%} of it)", file=sys.stderr)
    if run.tracking:
        if cfg.log_with == "wandb":
            (out / "wandb").mkdir(parents=True, exist_ok=True)  # wandb's run directory, under OUT
        accelerator.init_trackers(cfg.project, config={k: str(v) if isinstance(v, (list, tuple, dict)) else v
                                                       for k, v in run.training_dict.items()},
                                  init_kwargs={"wandb": {"dir": str(out), "name": cfg.run_name or out.name}})
    return run, start


def train_step(run: Run, window: LogWindow, step: int) -> None:
    """Optimizer step `step` (0-based) over cfg.grad_accum micro-batches; adds each micro-batch's loss to
    `window`. A loss that is NaN or infinite stops the run before it reaches the weights."""
    cfg, accelerator, model = run.cfg, run.accelerator, run.model
    for _ in range(cfg.grad_accum):
        batch = run.sampler.sample().to(accelerator.device)
        with accelerator.accumulate(model):
            output = model(batch)
            loss = float(output.loss.detach())
            if not math.isfinite(loss):
                raise SeqrlError(diverged_message(run, step + 1, loss))
            accelerator.backward(output.loss)
            if accelerator.sync_gradients and cfg.grad_clip > 0:
                accelerator.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            run.optimizer.step()
            run.optimizer.zero_grad(set_to_none=True)
            if run.ema is not None and accelerator.sync_gradients:
                run.ema.update(accelerator.unwrap_model(model))
        window.add(loss, {k: float(v) for k, v in output.metrics.items()})
    run.scheduler.step()


def diverged_message(run: Run, step: int, loss: float) -> str:
    kept = checkpoints(run.out)
    where = (f"{run.out} holds the model of the last checkpoint, {kept[-1].name}" if kept
             else "no checkpoint was written yet")
    return (f"training diverged at step {step}: the loss is {loss}; {where} (try a lower --lr, --grad-clip, or "
            f"check --return-scale)")


def log_metrics(run: Run, metrics: dict[str, float], step: int) -> None:
    """Append to OUT/metrics.jsonl (main process) and send to the tracker."""
    if run.tracking:
        run.accelerator.log(metrics, step=step)
    if run.main:
        with open(run.out / METRICS_FILE, "a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")


def validation_metrics(run: Run) -> dict[str, float]:
    """The head's loss and metrics on the held-out batches (eval mode: no dropout), as val/*."""
    if not run.val_batches:
        return {}
    sums: dict[str, float] = {}
    with run.evaluated() as model, torch.no_grad():
        was_training = model.training
        model.eval()
        for batch in run.val_batches:
            output = model(batch.to(run.accelerator.device))
            for k, v in {"loss": output.loss, **output.metrics}.items():
                sums[f"val/{k}"] = sums.get(f"val/{k}", 0.0) + float(v)
        model.train(was_training)
    return {k: v / len(run.val_batches) for k, v in sums.items()}


def periodic_eval(run: Run, step: int, bar: Any) -> None:
    """Roll the current model out in its env (main process), log the result, and return to training."""
    if run.main:
        with torch.random.fork_rng(), run.evaluated() as model:
            results = evaluate_during_training(model, run.cfg, run.spec)
        log_metrics(run, results, step)
        bar.write(f"step {step}: eval return {results['eval/mean_return']:.1f}"
                  + (f" (normalized {results['eval/normalized_score']:.1f})"
                     if "eval/normalized_score" in results else ""))
    run.model.train()
    run.accelerator.wait_for_everyone()


def evaluate_during_training(model: torch.nn.Module, cfg: TrainConfig, spec: DataSpec) -> dict[str, float]:
    """cfg.eval_episodes episodes at cfg.eval_target (default: the data's best return) -> eval/* metrics."""
    was_training = model.training
    target = cfg.eval_target if cfg.eval_target is not None else spec.return_max
    (res,) = evaluate(model, spec.env_id, [target], episodes=cfg.eval_episodes, num_envs=cfg.eval_episodes,
                      seed=PERIODIC_EVAL_SEED, env_kwargs=spec.env_kwargs, progress=True)
    model.train(was_training)
    out = {"eval/mean_return": res["mean_return"], "eval/std_return": res["std_return"]}
    if res["normalized_score"] is not None:
        out["eval/normalized_score"] = res["normalized_score"]
    return out


def fit(cfg: TrainConfig, model_cfg: Any, data: Optional[Episodes] = None) -> Path:
    """Train `cfg.algo` on `cfg.dataset` (or the given `data`); returns OUT, which holds the model."""
    from tqdm.auto import tqdm

    run, start = setup(cfg, model_cfg, data)
    run.model.train()
    bar = tqdm(total=cfg.steps, initial=start, disable=not run.main, dynamic_ncols=True, desc=f"train {cfg.algo}")
    window = LogWindow()
    for step in range(start, cfg.steps):
        train_step(run, window, step)
        done = step + 1
        bar.update(1)
        if done % cfg.log_every == 0 or done == cfg.steps:
            metrics = {**window.means(cfg.grad_accum, run.scheduler.get_last_lr()[0]), **validation_metrics(run)}
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", sps=f"{metrics['steps_per_s']:.1f}")
            log_metrics(run, metrics, done)
            window = LogWindow()
        if cfg.eval_every and done % cfg.eval_every == 0 and run.spec.env_id:
            periodic_eval(run, done, bar)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save_checkpoint(run.out, done, run.accelerator, run.model, run.optimizer, run.scheduler, run.sampler,
                            run.training_dict, cfg.keep_checkpoints, dataclasses.asdict(model_cfg), run.ema,
                            run.fingerprint)
    bar.close()
    if run.main:
        with run.evaluated() as evaluated:
            save_pretrained(evaluated, run.out, {**run.training_dict, "trained_steps": cfg.steps})
    if run.tracking:
        run.accelerator.end_training()
    run.accelerator.wait_for_everyone()
    return run.out


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines past `step` (left by a run killed after its last checkpoint), and a torn last line
    (what a kill, a power loss or a full disk leaves), with a warning."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines()
    kept = []
    for i, line in enumerate(lines):
        try:
            record = json.loads(line) if line else None
        except json.JSONDecodeError:
            if i < len(lines) - 1:
                raise SeqrlError(f"{path} is corrupt at line {i + 1} (not JSON); move it away to resume") from None
            print(f"warning: dropped a torn last line of {path}", file=sys.stderr)
            continue
        if isinstance(record, dict) and record.get("step", step + 1) <= step:
            kept.append(line)
    write_atomic(path, "".join(ln + "\n" for ln in kept))
