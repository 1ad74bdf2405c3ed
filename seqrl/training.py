"""fit(): the one trainer for every head, over accelerate.Accelerator.

A checkpoint (OUT/checkpoints/step-N) holds model weights (safetensors), the optimizer state
(torch.save of tensors and numbers, read back with weights_only=True), scheduler/step state (JSON),
and per-process RNG and sampler state (safetensors): nothing is unpickled on resume. It is written to
a hidden temporary directory and renamed into place, so a directory named step-N is always complete.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from seqrl.config import TrainConfig, check_choice, check_positive, to_jsonable
from seqrl.data.episodes import Episodes
from seqrl.data.importers import load_source
from seqrl.data.spec import DataSpec
from seqrl.data.targets import top_percent_episodes
from seqrl.data.windows import FlatEpisodes, WindowSampler
from seqrl.errors import SeqrlError
from seqrl.heads import get_head
from seqrl.hub import save_pretrained, write_model_files

CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"


def make_spec(data: Episodes, source: str, max_ep_len: Optional[int] = None) -> DataSpec:
    """DataSpec from a validated dataset: dimensions, action bounds, state statistics, return statistics."""
    md = data.metadata
    obs = np.concatenate([e["observations"] for e in data.episodes]).astype(np.float64)
    act = np.concatenate([e["actions"] for e in data.episodes])
    returns = data.returns
    discrete = data.discrete
    space = md.get("action_space") or {}
    if discrete:
        n = int(space.get("n", int(act.max()) + 1))
        low, high, act_dim = [], [], 1
    else:
        n, act_dim = 0, act.shape[1]
        if space.get("type") == "Box":
            low, high = list(space["low"]), list(space["high"])
        else:  # no env known: the data's own range, widened by 1 where a dimension is constant
            lo, hi = act.min(0), act.max(0)
            flat_dim = hi <= lo
            low, high = np.where(flat_dim, lo - 1, lo).tolist(), np.where(flat_dim, hi + 1, hi).tolist()
    longest = int(data.lengths.max())
    goals = np.concatenate([e["achieved_goal"] for e in data.episodes]).astype(np.float64) if data.has_goals else None
    goal_fields = {} if goals is None else {"goal_dim": goals.shape[1], "goal_mean": goals.mean(0).tolist(),
                                            "goal_std": np.maximum(goals.std(0), 1e-6).tolist()}
    return DataSpec(**goal_fields,
        obs_dim=obs.shape[1], act_dim=act_dim, discrete=discrete, num_actions=n, action_low=low, action_high=high,
        state_mean=obs.mean(0).tolist(), state_std=np.maximum(obs.std(0), 1e-6).tolist(),
        max_ep_len=max(max_ep_len or md.get("max_episode_steps") or 0, longest), longest_episode=longest,
        reward_scale=max(float(np.mean(np.abs(np.concatenate([e["rewards"] for e in data.episodes])))), 1e-6),
        env_id=md.get("env_id"), env_kwargs=md.get("env_kwargs", {}), dataset=source,
        return_min=float(returns.min()), return_mean=float(returns.mean()), return_max=float(returns.max()),
        ref_min_return=md.get("ref_min_return"), ref_max_return=md.get("ref_max_return"))


def top_percent_weights(data: Episodes, percent: float) -> Optional[torch.Tensor]:
    """Per-step sampling weights keeping only the best `percent`% episodes (None: all, uniform)."""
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
    check_choice(cfg.schedule, ("constant", "cosine"), "--schedule")
    check_choice(cfg.mixed_precision, ("no", "bf16", "fp16"), "--mixed-precision")
    check_choice(cfg.log_with, ("none", "wandb", "tensorboard"), "--log-with")
    check_choice(cfg.window_anchor, ("end", "start"), "--window-anchor")
    if not 0 <= cfg.betas[0] < 1 or not 0 <= cfg.betas[1] < 1:
        raise SeqrlError(f"--betas must lie in [0, 1); got {cfg.betas}")


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of --lr after `step` optimizer steps: linear warmup, then constant or cosine to 10%."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return 1.0
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Decay matrices and embeddings (ndim >= 2); leave biases and LayerNorm weights alone."""
    params = [p for p in model.parameters() if p.requires_grad]
    return [{"params": [p for p in params if p.ndim >= 2], "weight_decay": weight_decay},
            {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]


def checkpoints(out: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    d = out / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith("step-") and p.name[5:].isdigit()]
    return sorted(found, key=lambda p: int(p.name[5:]))


def fit(cfg: TrainConfig, model_cfg: Any, data: Optional[Episodes] = None) -> Path:
    """Train `cfg.algo` on `cfg.dataset` (or the given `data`); returns OUT, which holds the model."""
    from accelerate import Accelerator
    from tqdm.auto import tqdm

    check_train_config(cfg)
    head = get_head(cfg.algo)
    if not isinstance(model_cfg, head.config_cls):
        raise SeqrlError(f"--algo {cfg.algo} needs a {head.config_cls.__name__}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    existing = checkpoints(out)
    if existing and not cfg.resume:
        raise SeqrlError(f"{out} already holds a run (checkpoint {existing[-1].name}); pass --resume or a new --out")
    data = data if data is not None else load_source(cfg.dataset, cfg.env)
    spec = make_spec(data, cfg.dataset)
    log_with = None if cfg.log_with == "none" else cfg.log_with
    if log_with == "wandb":
        os.environ.setdefault("WANDB_MODE", "offline")
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state()  # a second fit() in one process may change mixed precision; keeps the process group
    accelerator = Accelerator(mixed_precision=cfg.mixed_precision, gradient_accumulation_steps=cfg.grad_accum,
                              log_with=log_with, project_dir=str(out))
    main = accelerator.is_main_process

    # heads with a value token (TT) get discounted values, with the termination penalty, in their batches
    flat = FlatEpisodes(data, discount=getattr(model_cfg, "discount", None),
                        termination_penalty=getattr(model_cfg, "termination_penalty", 0.0))
    torch.manual_seed(cfg.seed)
    model = head.model_cls(model_cfg, spec)
    if hasattr(model, "fit_tokenizer"):  # TT's bins are fitted on the training data and saved with the weights
        model.fit_tokenizer(flat)
    torch.manual_seed(cfg.seed + accelerator.process_index)  # dropout differs across processes
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg))
    model, optimizer = accelerator.prepare(model, optimizer)
    sampler = WindowSampler(flat, model_cfg.context_len, cfg.batch_size,
                            seed=cfg.seed * 7919 + accelerator.process_index,
                            weights=top_percent_weights(data, cfg.top_percent),
                            hindsight_goals=getattr(model_cfg, "conditioning", None) == "goal",
                            anchor=cfg.window_anchor)
    training_dict = to_jsonable(replace(cfg, resume=False))

    start = 0
    if cfg.resume and existing:
        start = load_checkpoint(existing[-1], accelerator, model, optimizer, scheduler, sampler, training_dict,
                                model_cfg)
        if main:
            print(f"resumed from {existing[-1]} (step {start})")
    elif cfg.resume and main:
        print(f"no checkpoint in {out / CHECKPOINT_DIR}; starting from step 0")
    if main:
        out.mkdir(parents=True, exist_ok=True)
        save_pretrained(accelerator.unwrap_model(model), out, {**training_dict, "trained_steps": start})
        _truncate_metrics(out / METRICS_FILE, start)
    if log_with:
        accelerator.init_trackers(out.name, config={k: str(v) if isinstance(v, (list, tuple, dict)) else v
                                                   for k, v in training_dict.items()})

    model.train()
    bar = tqdm(total=cfg.steps, initial=start, disable=not main, dynamic_ncols=True, desc=f"train {cfg.algo}")
    window_loss, window_n, t_window = 0.0, 0, time.perf_counter()
    for step in range(start, cfg.steps):
        for _ in range(cfg.grad_accum):
            batch = sampler.sample().to(accelerator.device)
            with accelerator.accumulate(model):
                output = model(batch)
                accelerator.backward(output.loss)
                if accelerator.sync_gradients and cfg.grad_clip > 0:
                    accelerator.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
            window_loss += float(output.loss.detach())
            window_n += 1
        scheduler.step()
        done = step + 1
        bar.update(1)
        if done % cfg.log_every == 0 or done == cfg.steps:
            elapsed = time.perf_counter() - t_window
            metrics = {"loss": window_loss / window_n, "lr": scheduler.get_last_lr()[0],
                       "steps_per_s": window_n / cfg.grad_accum / elapsed}
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", sps=f"{metrics['steps_per_s']:.1f}")
            _log(accelerator, out, metrics, done, log_with)
            window_loss, window_n, t_window = 0.0, 0, time.perf_counter()
        if cfg.eval_every and done % cfg.eval_every == 0 and spec.env_id:
            if main:
                with torch.random.fork_rng():
                    results = evaluate_during_training(accelerator.unwrap_model(model), cfg, spec)
                _log(accelerator, out, results, done, log_with)
                bar.write(f"step {done}: eval return {results['eval/mean_return']:.1f}"
                          + (f" (normalized {results['eval/normalized_score']:.1f})"
                             if "eval/normalized_score" in results else ""))
            model.train()
            accelerator.wait_for_everyone()
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save_checkpoint(out, done, accelerator, model, optimizer, scheduler, sampler, training_dict,
                            cfg.keep_checkpoints, dataclasses.asdict(model_cfg))
    bar.close()
    if main:
        save_pretrained(accelerator.unwrap_model(model), out, {**training_dict, "trained_steps": cfg.steps})
    if log_with:
        accelerator.end_training()
    accelerator.wait_for_everyone()
    return out


def evaluate_during_training(model: torch.nn.Module, cfg: TrainConfig, spec: DataSpec) -> dict[str, float]:
    from seqrl.evaluation.evaluate import evaluate

    was_training = model.training
    target = cfg.eval_target if cfg.eval_target is not None else spec.return_max
    (res,) = evaluate(model, spec.env_id, [target], episodes=cfg.eval_episodes, num_envs=cfg.eval_episodes,
                      seed=10_000, env_kwargs=spec.env_kwargs)
    model.train(was_training)
    out = {"eval/mean_return": res["mean_return"], "eval/std_return": res["std_return"]}
    if res["normalized_score"] is not None:
        out["eval/normalized_score"] = res["normalized_score"]
    return out


def _log(accelerator: Any, out: Path, metrics: dict[str, float], step: int, log_with: Optional[str]) -> None:
    if log_with:
        accelerator.log(metrics, step=step)
    if accelerator.is_main_process:
        with open(out / METRICS_FILE, "a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines past `step` (left by a run killed after its last checkpoint)."""
    if not path.is_file():
        return
    lines = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
    path.write_text("".join(ln + "\n" for ln in lines))


# ---------------------------------------------------------------- checkpoints


def _rng_state(sampler: WindowSampler) -> dict[str, torch.Tensor]:
    state = {"torch_cpu": torch.get_rng_state(), "sampler": sampler.state_dict()["generator"]}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            state[f"torch_cuda_{i}"] = s
    return state


def save_checkpoint(out: Path, step: int, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], keep: int,
                    model_dict: dict[str, Any]) -> Path:
    """Write OUT/checkpoints/step-N atomically (temporary directory, then rename)."""
    root = out / CHECKPOINT_DIR
    final = root / f"step-{step}"
    tmp = root / f".tmp-step-{step}"
    if accelerator.is_main_process:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    save_file(_rng_state(sampler), str(tmp / f"rng-{accelerator.process_index}.safetensors"))
    if accelerator.is_main_process:
        # config.json + model.safetensors: a checkpoint is also a model directory (`seqrl eval OUT/checkpoints/step-N`)
        write_model_files(accelerator.unwrap_model(model), tmp, {**training_dict, "trained_steps": step})
        torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
        state = {"step": step, "scheduler": scheduler.state_dict(), "training": training_dict,
                 "model": model_dict, "num_processes": accelerator.num_processes}
        if accelerator.scaler is not None:
            state["scaler"] = accelerator.scaler.state_dict()
        (tmp / "state.json").write_text(json.dumps(state))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        save_pretrained(accelerator.unwrap_model(model), out, {**training_dict, "trained_steps": step})
        for old in checkpoints(out)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()
    return final


# options a resumed run may change (--steps only with a constant schedule: cosine decays toward --steps)
RESUME_MAY_DIFFER = {"out", "steps", "resume", "eval_every", "eval_episodes", "eval_target", "log_every", "log_with",
                     "checkpoint_every", "keep_checkpoints", "threads"}


def load_checkpoint(path: Path, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], model_cfg: Any) -> int:
    """Restore everything saved by save_checkpoint; returns the step to continue from.

    A model option the checkpoint does not record (added to seqrl after it was written) counts as its default.
    """
    state = json.loads((path / "state.json").read_text())
    defaults = {f.name: f.default for f in dataclasses.fields(model_cfg) if f.default is not dataclasses.MISSING}
    saved = {**state["training"], **(json.loads(json.dumps({**defaults, **state["model"]})) if "model" in state else {})}
    model_dict = dataclasses.asdict(model_cfg)
    current = {**training_dict, **(json.loads(json.dumps(model_dict)) if "model" in state else {})}
    may_differ = RESUME_MAY_DIFFER - ({"steps"} if training_dict["schedule"] == "cosine" else set())
    changed = [k for k in current if k not in may_differ and saved.get(k) != current[k]]
    if changed:
        raise SeqrlError(f"--resume with different options than the checkpoint: "
                         + ", ".join(f"--{k.replace('_', '-')} {saved.get(k)!r} -> {current[k]!r}"
                                     for k in changed))
    if state["num_processes"] != accelerator.num_processes:
        raise SeqrlError(f"checkpoint was written by {state['num_processes']} processes, this run has "
                         f"{accelerator.num_processes}")
    accelerator.unwrap_model(model).load_state_dict(load_file(str(path / "model.safetensors")))
    optimizer.load_state_dict(torch.load(path / "optimizer.pt", map_location="cpu", weights_only=True))
    scheduler.load_state_dict(state["scheduler"])
    if accelerator.scaler is not None and "scaler" in state:
        accelerator.scaler.load_state_dict(state["scaler"])
    rng = load_file(str(path / f"rng-{accelerator.process_index}.safetensors"))
    torch.set_rng_state(rng["torch_cpu"])
    sampler.load_state_dict({"generator": rng["sampler"]})
    if torch.cuda.is_available():
        torch.cuda.set_rng_state_all([rng[k] for k in sorted(rng) if k.startswith("torch_cuda_")])
    return int(state["step"])
