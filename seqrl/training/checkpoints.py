"""Resumable checkpoints: OUT/checkpoints/step-N.

A checkpoint holds model weights (safetensors), the optimizer state (torch.save of tensors and numbers,
read back with weights_only=True), scheduler/step state (JSON), and per-process RNG and sampler state
(safetensors): nothing is unpickled on resume. It is written to a hidden temporary directory and renamed
into place, so a directory named step-N is always complete. A checkpoint is also a model directory
(`seqrl eval OUT/checkpoints/step-N`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from seqrl.data.windows import WindowSampler
from seqrl.errors import SeqrlError
from seqrl.hub import save_pretrained, write_model_files

CHECKPOINT_DIR = "checkpoints"
# options a resumed run may change (--steps only with a constant schedule: cosine decays toward --steps)
RESUME_MAY_DIFFER = {"out", "steps", "resume", "eval_every", "eval_episodes", "eval_target", "log_every", "log_with",
                     "checkpoint_every", "keep_checkpoints", "threads"}


def checkpoints(out: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    d = out / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith("step-") and p.name[5:].isdigit()]
    return sorted(found, key=lambda p: int(p.name[5:]))


def _rng_state(sampler: WindowSampler) -> dict[str, torch.Tensor]:
    state = {"torch_cpu": torch.get_rng_state(), "sampler": sampler.state_dict()["generator"]}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            state[f"torch_cuda_{i}"] = s
    return state


def save_checkpoint(out: Path, step: int, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], keep: int,
                    model_dict: dict[str, Any]) -> Path:
    """Write OUT/checkpoints/step-N atomically (temporary directory, then rename); keep the newest `keep`."""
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


def load_checkpoint(path: Path, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], model_cfg: Any) -> int:
    """Restore everything saved by save_checkpoint; returns the step to continue from.

    A model option the checkpoint does not record (added to seqrl after it was written) counts as its default.
    """
    state = json.loads((path / "state.json").read_text())
    defaults = {f.name: f.default for f in dataclasses.fields(model_cfg) if f.default is not dataclasses.MISSING}
    saved_model = json.loads(json.dumps({**defaults, **state["model"]})) if "model" in state else {}
    saved = {**state["training"], **saved_model}
    model_dict = dataclasses.asdict(model_cfg)
    current = {**training_dict, **(json.loads(json.dumps(model_dict)) if "model" in state else {})}
    may_differ = RESUME_MAY_DIFFER - ({"steps"} if training_dict["schedule"] == "cosine" else set())
    changed = [k for k in current if k not in may_differ and saved.get(k) != current[k]]
    if changed:
        raise SeqrlError("--resume with different options than the checkpoint: "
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
