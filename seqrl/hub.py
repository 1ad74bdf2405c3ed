"""Models on disk and on the Hugging Face Hub: config.json + model.safetensors, a model card, push.

config.json holds everything needed to run the model: {"seqrl_version", "algo", "model": head
hyperparameters, "data": DataSpec (spaces, normalization, env, return statistics), "training": the
resolved training config}. No pickle anywhere; loading never executes code from the repo.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Optional

import torch
from safetensors.torch import save_file

from seqrl import __version__
from seqrl.data.spec import DataSpec
from seqrl.errors import SeqrlError
from seqrl.files import load_tensors, read_json, read_json_object
from seqrl.heads import HEADS, algo_of, get_head

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
EVALS_DIR = "evals"  # MODEL/evals/NAME.json: one file per `seqrl eval --save-eval NAME`
SAVE_PREFIX = ".save-"  # save_pretrained's temporary directory inside the model directory


def model_config_dict(model: torch.nn.Module, training: Optional[dict[str, Any]] = None) -> dict[str, Any]:
    return {"seqrl_version": __version__, "algo": algo_of(model), "model": dataclasses.asdict(model.cfg),
            "data": model.spec.to_dict(), "training": training or {}}


def write_model_files(model: torch.nn.Module, directory: Path, training: Optional[dict[str, Any]] = None) -> None:
    """Write config.json and model.safetensors into an existing directory (overwrites those two)."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(directory / WEIGHTS_NAME), metadata={"format": "pt"})
    (directory / CONFIG_NAME).write_text(json.dumps(model_config_dict(model, training), indent=2))


def save_pretrained(model: torch.nn.Module, path: str | os.PathLike, training: Optional[dict[str, Any]] = None) -> Path:
    """Save a model directory; the two files are replaced atomically (write elsewhere, then rename)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=SAVE_PREFIX, dir=path))
    try:
        write_model_files(model, tmp, training)
        for name in (WEIGHTS_NAME, CONFIG_NAME):
            os.replace(tmp / name, path / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def resolve_model_dir(path_or_repo_id: str) -> Path:
    """A local model directory, or a Hub repo id downloaded (config, weights, card only) to the HF cache."""
    path = Path(path_or_repo_id)
    if path.is_dir():
        if not (path / CONFIG_NAME).is_file() or not (path / WEIGHTS_NAME).is_file():
            raise SeqrlError(f"{path} is not a saved seqrl model (needs {CONFIG_NAME} and {WEIGHTS_NAME})")
        return path
    if path.exists() or path_or_repo_id.startswith((".", "/")) or path_or_repo_id.count("/") != 1:
        raise SeqrlError(f"model {path_or_repo_id!r} not found: not a model directory or a Hub repo id (user/name)")
    from huggingface_hub import snapshot_download

    try:
        local = snapshot_download(path_or_repo_id, allow_patterns=[CONFIG_NAME, WEIGHTS_NAME, "README.md",
                                                                    f"{EVALS_DIR}/*.json"])
    except Exception as e:  # offline, missing repo, auth: one line either way
        raise SeqrlError(f"cannot download model {path_or_repo_id!r} from the Hub: {type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}") from None
    return resolve_model_dir(local)


def from_pretrained(path_or_repo_id: str) -> torch.nn.Module:
    """Load a model saved by `save_pretrained` from a directory or a Hub repo id (eval mode)."""
    directory = resolve_model_dir(path_or_repo_id)
    cfg = read_json_object(directory / CONFIG_NAME)
    if cfg.get("algo") not in HEADS:
        raise SeqrlError(f"{directory / CONFIG_NAME} is not a seqrl model config: algo {cfg.get('algo')!r} is none "
                         f"of {', '.join(HEADS)}")
    try:
        head = get_head(cfg["algo"])
        names = {f.name for f in dataclasses.fields(head.config_cls)}
        model_cfg = head.config_cls(**{k: v for k, v in cfg["model"].items() if k in names})
        spec = DataSpec.from_dict(cfg["data"])
    except (KeyError, TypeError, AttributeError) as e:
        raise SeqrlError(f"{directory / CONFIG_NAME} is not a valid seqrl model config: {e!r}") from None
    model = head.model_cls(model_cfg, spec)
    state = load_tensors(directory / WEIGHTS_NAME)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise SeqrlError(f"{directory / WEIGHTS_NAME} does not match its config: missing {missing[:3]}, "
                         f"unexpected {unexpected[:3]}")
    return model.eval()


# ---------------------------------------------------------------- model card and push


def model_card_text(config: dict[str, Any], eval_results: Optional[list[dict[str, Any]]], repo_id: str) -> str:
    """README.md with YAML metadata (library, tags, env, dataset, model-index from eval results)."""
    import yaml

    data = config.get("data", {})
    env_id = data.get("env_id") or "unknown"
    algo = config.get("algo", "dt")
    tags = ["reinforcement-learning", "offline-reinforcement-learning", *get_head(algo).tags, env_id, "seqrl"]
    meta: dict[str, Any] = {"library_name": "seqrl", "tags": tags}
    if data.get("dataset"):
        meta["datasets"] = [data["dataset"]] if "/" in data["dataset"] and not data["dataset"].startswith(
            (".", "/")) and not data["dataset"].endswith((".hdf5", ".parquet")) else []
        if not meta["datasets"]:
            del meta["datasets"]
    if eval_results:
        best = max(eval_results, key=lambda r: r["mean_return"])
        metrics = [{"type": "mean_reward", "name": "mean_reward",
                    "value": f"{best['mean_return']:.2f} +/- {best['std_return']:.2f}"}]
        if best.get("normalized_score") is not None:
            metrics.append({"type": "normalized_score", "name": "normalized_score",
                            "value": round(best["normalized_score"], 2)})
        meta["model-index"] = [{"name": f"{algo}-{env_id}", "results": [{
            "task": {"type": "reinforcement-learning", "name": "reinforcement-learning"},
            "dataset": {"type": env_id, "name": env_id}, "metrics": metrics}]}]
    lines = ["---", yaml.safe_dump(meta, sort_keys=False).strip(), "---", "",
             f"# {algo.upper()} on {env_id}", "",
             f"A seqrl `{algo}` model trained offline on `{data.get('dataset', '?')}` "
             f"(data returns {data.get('return_min', 0):.1f} / {data.get('return_mean', 0):.1f} / "
             f"{data.get('return_max', 0):.1f} min/mean/max).", "",
             "```python", "from seqrl.hub import from_pretrained", f'model = from_pretrained("{repo_id}")', "```", "",
             f"Evaluate: `seqrl eval {repo_id} --env {env_id} --target R`.", ""]
    if eval_results:
        lines += ["| target | mean return | std | normalized | episodes |", "|---|---|---|---|---|"]
        for r in eval_results:
            ns = "" if r.get("normalized_score") is None else f"{r['normalized_score']:.1f}"
            lines.append(f"| {r['target_return']:g} | {r['mean_return']:.1f} | {r['std_return']:.1f} | {ns} | "
                         f"{r['episodes']} |")
        lines.append("")
    return "\n".join(lines)


def eval_run(directory: Path, name: Optional[str] = None) -> Optional[Path]:
    """The saved evaluation `name` of a model directory (default: the newest), or None when it has none."""
    if name is not None:
        path = directory / EVALS_DIR / f"{name}.json"
        if not path.is_file():
            raise SeqrlError(f"{path} does not exist: save it with `seqrl eval {directory} --save-eval {name}`")
        return path
    runs = sorted((directory / EVALS_DIR).glob("*.json"), key=lambda p: p.stat().st_mtime)
    return runs[-1] if runs else None


def push_to_hub(model_dir: str, repo_id: str, private: bool = False, api: Any = None,
                eval_name: Optional[str] = None, dry_run: Optional[str] = None) -> list[str]:
    """Upload config, weights, one saved evaluation (`eval_name`, default: the newest) and a generated card
    as one commit; returns the files sent. dry_run: write exactly those files into that new directory
    instead (no network)."""
    from huggingface_hub import CommitOperationAdd, HfApi

    directory = resolve_model_dir(model_dir)
    config = read_json_object(directory / CONFIG_NAME)
    results_path = eval_run(directory, eval_name)
    results = read_json(results_path) if results_path is not None else None
    card = model_card_text(config, results, repo_id).encode()
    ops = [CommitOperationAdd(path_in_repo=CONFIG_NAME, path_or_fileobj=str(directory / CONFIG_NAME)),
           CommitOperationAdd(path_in_repo=WEIGHTS_NAME, path_or_fileobj=str(directory / WEIGHTS_NAME)),
           CommitOperationAdd(path_in_repo="README.md", path_or_fileobj=card)]
    if results_path is not None:
        ops.append(CommitOperationAdd(path_in_repo=f"{EVALS_DIR}/{results_path.name}",
                                      path_or_fileobj=str(results_path)))
    if dry_run is not None:
        write_dry_run(Path(dry_run), ops)
        return [op.path_in_repo for op in ops]
    api = api or HfApi()
    try:
        api.create_repo(repo_id, exist_ok=True, private=private)
        api.create_commit(repo_id, operations=ops, commit_message="Upload seqrl model")
    except Exception as e:  # network or auth failures
        reason = str(e).splitlines()[0] if str(e) else ""
        raise SeqrlError(f"push to {repo_id!r} failed: {type(e).__name__}: {reason}") from None
    return [op.path_in_repo for op in ops]


def write_dry_run(directory: Path, ops: list[Any]) -> None:
    """The files of a Hub commit written locally: the directory appears only once complete."""
    if directory.exists():
        raise SeqrlError(f"--dry-run {directory} already exists; choose a new directory")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        for op in ops:
            target = tmp / op.path_in_repo
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(op.path_or_fileobj, bytes):
                target.write_bytes(op.path_or_fileobj)
            else:
                shutil.copyfile(op.path_or_fileobj, target)
        os.replace(tmp, directory)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
