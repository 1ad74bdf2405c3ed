"""Resumable checkpoints: OUT/checkpoints/step-N.

A checkpoint holds model weights, the optimizer's tensors and per-process RNG and sampler state as
safetensors, and the optimizer's settings, scheduler and step as JSON: no pickle. It is written to a
hidden temporary directory and renamed into place, and an old one is renamed to a hidden name before it
is removed, so a directory named step-N is always complete. Hidden leftovers of a killed run are removed
when the next run starts. A checkpoint is also a model directory (`seqrl eval OUT/checkpoints/step-N`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Optional

import torch
from safetensors.torch import save_file

from seqrl.data.windows import WindowSampler
from seqrl.errors import SeqrlError
from seqrl.files import load_tensors, read_json_object
from seqrl.hub import SAVE_PREFIX, WEIGHTS_NAME, save_pretrained, write_model_files
from seqrl.training.optim import EMA, evaluated_weights

CHECKPOINT_DIR = "checkpoints"
OPTIMIZER_TENSORS = "optimizer.safetensors"
OPTIMIZER_SETTINGS = "optimizer.json"
LEGACY_OPTIMIZER = "optimizer.pt"  # written by seqrl 0.1 checkpoints: torch.save, read with weights_only=True
STATE_FILE = "state.json"
RAW_WEIGHTS = "raw.safetensors"  # with --ema: the weights training continues from (model.safetensors: the average)
TMP_PREFIX, OLD_PREFIX = ".tmp-step-", ".old-step-"
FINGERPRINT_BYTES = 1 << 20  # a local dataset's fingerprint hashes its files' sizes and first MiB
# options a resumed run may change (--steps only with a constant schedule: cosine and linear decay toward --steps)
RESUME_MAY_DIFFER = {"out", "steps", "resume", "eval_every", "eval_episodes", "eval_target", "log_every", "log_with",
                     "checkpoint_every", "keep_checkpoints", "threads", "project", "run_name"}


def checkpoints(out: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    d = out / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith("step-") and p.name[5:].isdigit()]
    return sorted(found, key=lambda p: int(p.name[5:]))


def clean_leftovers(out: Path) -> list[Path]:
    """Remove the hidden directories a killed run leaves: half-written and half-removed checkpoints, and the
    temporary directories of a model save. -> what was removed."""
    found = []
    root = out / CHECKPOINT_DIR
    if root.is_dir():
        found += [p for p in root.iterdir() if p.name.startswith((TMP_PREFIX, OLD_PREFIX))]
    if out.is_dir():
        found += [p for p in out.iterdir() if p.is_dir() and p.name.startswith(SAVE_PREFIX)]
    for p in found:
        shutil.rmtree(p, ignore_errors=True)
    return found


def remove_checkpoint(path: Path) -> None:
    """Rename to a hidden name first, so a kill mid-removal never leaves a visible, incomplete step-N."""
    hidden = path.with_name(OLD_PREFIX + path.name[len("step-"):])
    os.replace(path, hidden)
    shutil.rmtree(hidden, ignore_errors=True)


def optimizer_files(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer state_dict as (tensors for safetensors, JSON settings): per-parameter tensors become
    "state.{index}.{name}"; numbers and the param groups go to JSON, tuples remembered as such."""
    tensors, numbers = {}, {}
    for index, per_param in state["state"].items():
        for name, value in per_param.items():
            if torch.is_tensor(value):
                tensors[f"state.{index}.{name}"] = value.detach().cpu().contiguous()
            else:
                numbers[f"{index}.{name}"] = value
    tuples = sorted({k for g in state["param_groups"] for k, v in g.items() if isinstance(v, tuple)})
    return tensors, {"param_groups": state["param_groups"], "numbers": numbers, "tuples": tuples}


def optimizer_state(tensors: dict[str, torch.Tensor], settings: dict[str, Any]) -> dict[str, Any]:
    """The inverse of optimizer_files."""
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, index, name = key.split(".", 2)
        state.setdefault(int(index), {})[name] = value
    for key, value in settings["numbers"].items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    groups = [{k: tuple(v) if k in settings["tuples"] else v for k, v in g.items()} for g in settings["param_groups"]]
    return {"state": state, "param_groups": groups}


def dataset_fingerprint(source: str) -> Optional[str]:
    """sha256 over a local dataset's files (relative path, size, first MiB); None for ids that are not paths."""
    path = Path(source)
    if not path.exists():
        return None
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    digest = hashlib.sha256()
    for p in files:
        digest.update(f"{p.relative_to(path) if path.is_dir() else p.name}:{p.stat().st_size}:".encode())
        with open(p, "rb") as fh:
            digest.update(fh.read(FINGERPRINT_BYTES))
    return digest.hexdigest()


def same_source(a: Any, b: Any) -> bool:
    """Two dataset sources name the same data: equal text, or paths that resolve to the same place."""
    if a == b:
        return True
    if isinstance(a, str) and isinstance(b, str) and Path(a).exists() and Path(b).exists():
        return Path(a).resolve() == Path(b).resolve()
    return False


def _rng_state(sampler: WindowSampler) -> dict[str, torch.Tensor]:
    state = {"torch_cpu": torch.get_rng_state(), "sampler": sampler.state_dict()["generator"]}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            state[f"torch_cuda_{i}"] = s
    return state


def save_checkpoint(out: Path, step: int, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], keep: int,
                    model_dict: dict[str, Any], ema: Optional[EMA] = None,
                    fingerprint: Optional[str] = None) -> Path:
    """Write OUT/checkpoints/step-N atomically (temporary directory, then rename); keep the newest `keep`.
    With an EMA, model.safetensors holds the averaged weights (the model to evaluate) and raw.safetensors
    the ones training continues from. fingerprint: the dataset's (`dataset_fingerprint`), checked on resume."""
    root = out / CHECKPOINT_DIR
    final = root / f"step-{step}"
    tmp = root / f"{TMP_PREFIX}{step}"
    if accelerator.is_main_process:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    save_file(_rng_state(sampler), str(tmp / f"rng-{accelerator.process_index}.safetensors"))
    if accelerator.is_main_process:
        unwrapped = accelerator.unwrap_model(model)
        if ema is not None:
            save_file({k: v.detach().cpu().contiguous() for k, v in unwrapped.state_dict().items()},
                      str(tmp / RAW_WEIGHTS))
        with evaluated_weights(unwrapped, ema) as evaluated:
            write_model_files(evaluated, tmp, {**training_dict, "trained_steps": step})
        tensors, settings = optimizer_files(optimizer.state_dict())
        save_file(tensors, str(tmp / OPTIMIZER_TENSORS))
        (tmp / OPTIMIZER_SETTINGS).write_text(json.dumps(settings))
        state = {"step": step, "scheduler": scheduler.state_dict(), "training": training_dict,
                 "model": model_dict, "num_processes": accelerator.num_processes,
                 "dataset_fingerprint": fingerprint}
        if accelerator.scaler is not None:
            state["scaler"] = accelerator.scaler.state_dict()
        (tmp / STATE_FILE).write_text(json.dumps(state))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        if final.exists():
            remove_checkpoint(final)
        os.replace(tmp, final)
        with evaluated_weights(accelerator.unwrap_model(model), ema) as evaluated:
            save_pretrained(evaluated, out, {**training_dict, "trained_steps": step})
        for old in checkpoints(out)[:-keep]:
            remove_checkpoint(old)
    accelerator.wait_for_everyone()
    return final


def load_checkpoint(path: Path, accelerator: Any, model: Any, optimizer: Any, scheduler: Any,
                    sampler: WindowSampler, training_dict: dict[str, Any], model_cfg: Any,
                    ema: Optional[EMA] = None, fingerprint: Optional[str] = None) -> int:
    """Restore everything saved by save_checkpoint; returns the step to continue from. fingerprint: the
    dataset's now, refused when it differs from the checkpoint's.

    A model option the checkpoint does not record (added to seqrl after it was written) counts as its default.
    """
    state = read_json_object(path / STATE_FILE)
    defaults = {f.name: f.default for f in dataclasses.fields(model_cfg) if f.default is not dataclasses.MISSING}
    saved_model = json.loads(json.dumps({**defaults, **state["model"]})) if "model" in state else {}
    saved = {**state["training"], **saved_model}
    model_dict = dataclasses.asdict(model_cfg)
    current = {**training_dict, **(json.loads(json.dumps(model_dict)) if "model" in state else {})}
    may_differ = RESUME_MAY_DIFFER - ({"steps"} if training_dict["schedule"] != "constant" else set())
    changed = [k for k in current if k not in may_differ and saved.get(k) != current[k]
               and not (k == "dataset" and same_source(saved.get(k), current[k]))]
    if changed:
        raise SeqrlError("--resume with different options than the checkpoint: "
                         + ", ".join(f"--{k.replace('_', '-')} {saved.get(k)!r} -> {current[k]!r}"
                                     for k in changed))
    saved_fingerprint = state.get("dataset_fingerprint")
    if None not in (saved_fingerprint, fingerprint) and saved_fingerprint != fingerprint:
        raise SeqrlError(f"--resume: the data at {training_dict['dataset']} differs from the data {path.name} was "
                         "trained on (its files changed); pass the original data or a new --out")
    if state["num_processes"] != accelerator.num_processes:
        raise SeqrlError(f"checkpoint was written by {state['num_processes']} processes, this run has "
                         f"{accelerator.num_processes}")
    unwrapped = accelerator.unwrap_model(model)
    if ema is not None:
        averaged = load_tensors(path / WEIGHTS_NAME)
        unwrapped.load_state_dict(load_tensors(path / RAW_WEIGHTS))
        for name in ema.shadow:
            ema.shadow[name].copy_(averaged[name])
    else:
        unwrapped.load_state_dict(load_tensors(path / WEIGHTS_NAME))
    optimizer.load_state_dict(read_optimizer(path))
    scheduler.load_state_dict(state["scheduler"])
    if accelerator.scaler is not None and "scaler" in state:
        accelerator.scaler.load_state_dict(state["scaler"])
    rng = load_tensors(path / f"rng-{accelerator.process_index}.safetensors")
    torch.set_rng_state(rng["torch_cpu"])
    sampler.load_state_dict({"generator": rng["sampler"]})
    if torch.cuda.is_available():
        torch.cuda.set_rng_state_all([rng[k] for k in sorted(rng) if k.startswith("torch_cuda_")])
    return int(state["step"])


def read_optimizer(path: Path) -> dict[str, Any]:
    """The optimizer state of checkpoint `path` (safetensors + JSON; a seqrl 0.1 optimizer.pt read with
    weights_only=True, whose refusal of a non-tensor payload is a one-line error)."""
    if (path / OPTIMIZER_TENSORS).is_file() or not (path / LEGACY_OPTIMIZER).is_file():
        settings = read_json_object(path / OPTIMIZER_SETTINGS)
        try:
            return optimizer_state(load_tensors(path / OPTIMIZER_TENSORS), settings)
        except (KeyError, ValueError, TypeError) as e:
            raise SeqrlError(f"{path / OPTIMIZER_SETTINGS} is corrupt (bad optimizer state: {e})") from None
    try:
        return torch.load(path / LEGACY_OPTIMIZER, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle.UnpicklingError for a payload that is not plain tensors, EOFError, ...
        raise SeqrlError(f"{path / LEGACY_OPTIMIZER} is not trusted or is corrupt: it holds more than tensors and "
                         f"numbers, or is cut off ({type(e).__name__}); delete the checkpoint to start over") from None
