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
PICKLED_WEIGHTS = "pytorch_model.bin"
NORMALIZATION_NAME = "seqrl_normalization.json"  # beside an exported transformers model: what its config lacks
TRANSFORMERS_OPTIONS = ("dataset", "state_mean", "state_std", "return_scale", "context_len")
EVALS_DIR = "evals"  # MODEL/evals/NAME.json: one file per `seqrl eval --save-eval NAME`
REPLAY_NAME = "replay.mp4"  # the video `seqrl push --video` uploads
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


def resolve_model_dir(path_or_repo_id: str, revision: Optional[str] = None) -> Path:
    """A local model directory, or a Hub repo id (at `revision`) downloaded (config, weights, card, saved
    evaluations and normalization only) to the HF cache."""
    path = Path(path_or_repo_id)
    if path.is_dir():
        if (path / PICKLED_WEIGHTS).is_file() and not (path / WEIGHTS_NAME).is_file():
            raise SeqrlError(f"{path} holds {PICKLED_WEIGHTS}, a pickle: seqrl loads safetensors only (re-save it "
                             "with safe_serialization, the default of transformers' save_pretrained)")
        if not (path / CONFIG_NAME).is_file() or not (path / WEIGHTS_NAME).is_file():
            raise SeqrlError(f"{path} is not a saved seqrl model (needs {CONFIG_NAME} and {WEIGHTS_NAME})")
        return path
    if path.exists() or path_or_repo_id.startswith((".", "/")) or path_or_repo_id.count("/") != 1:
        raise SeqrlError(f"model {path_or_repo_id!r} not found: not a model directory or a Hub repo id (user/name)")
    from huggingface_hub import snapshot_download

    try:
        local = snapshot_download(path_or_repo_id, revision=revision,
                                  allow_patterns=[CONFIG_NAME, WEIGHTS_NAME, "README.md", NORMALIZATION_NAME,
                                                  f"{EVALS_DIR}/*.json"])
    except Exception as e:  # offline, missing repo, auth: one line either way
        raise SeqrlError(f"cannot download model {path_or_repo_id!r} from the Hub: {type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}") from None
    return resolve_model_dir(local)


def from_pretrained(path_or_repo_id: str, revision: Optional[str] = None, env: Optional[str] = None,
                    **transformers_options: Any) -> torch.nn.Module:
    """Load a model from a directory or a Hub repo id (eval mode): one saved by seqrl, or one saved by
    transformers' DecisionTransformerModel, whose missing statistics come from `transformers_options`
    (dataset, state_mean, state_std, return_scale, context_len; see `import_transformers`) and `env`."""
    directory = resolve_model_dir(path_or_repo_id, revision)
    cfg = read_json_object(directory / CONFIG_NAME)
    if cfg.get("model_type") == TRANSFORMERS_MODEL_TYPE and "algo" not in cfg:
        return import_transformers(directory, cfg, env=env, **transformers_options)
    given = [k for k, v in transformers_options.items() if v is not None]
    if given:
        raise SeqrlError(f"{', '.join('--' + k.replace('_', '-') for k in given)} apply only to models saved by "
                         f"transformers; {directory} is a seqrl model")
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


# ---------------------------------------------------------------- transformers DecisionTransformerModel


TRANSFORMERS_MODEL_TYPE = "decision_transformer"


def import_transformers(directory: Path, hf_config: dict[str, Any], dataset: Optional[str] = None,
                        state_mean: Optional[str] = None, state_std: Optional[str] = None,
                        return_scale: Optional[float] = None, context_len: Optional[int] = None,
                        env: Optional[str] = None) -> torch.nn.Module:
    """A seqrl DT holding the weights of a transformers DecisionTransformerModel directory, acting exactly as
    it does. What its config lacks comes from the arguments, or from the seqrl_normalization.json that
    `export_transformers` writes beside it; whatever is still missing is one error naming the options."""
    from seqrl.data.importers import load_source
    from seqrl.models.dt import DecisionTransformer
    from seqrl.models.transformers_dt import dt_config_of, seqrl_state_dict

    saved = read_json_object(directory / NORMALIZATION_NAME) if (directory / NORMALIZATION_NAME).is_file() else {}
    return_scale = return_scale if return_scale is not None else saved.get("return_scale")
    context_len = context_len if context_len is not None else saved.get("context_len")
    missing = [name for name, value in (("--return-scale", return_scale), ("--context-len", context_len))
               if value is None]
    if dataset is None and (state_mean is None) != (state_std is None):
        raise SeqrlError("--state-mean and --state-std go together")
    if dataset is None and state_mean is None and "state_mean" not in saved:
        missing.append("--dataset (or --state-mean and --state-std)")
    if missing:
        raise SeqrlError(f"{directory} was saved by transformers' DecisionTransformerModel, whose config does not "
                         f"record what seqrl needs: pass {', '.join(missing)}")
    obs_dim, act_dim = int(hf_config["state_dim"]), int(hf_config["act_dim"])
    # transformers' tanh actions go to env.step as they are; a model seqrl exported records its own bounds
    unit = {"action_low": saved.get("action_low", [-1.0] * act_dim), "action_high": saved.get("action_high",
                                                                                             [1.0] * act_dim)}
    if dataset is not None:
        spec = DataSpec.from_episodes(load_source(dataset, env), dataset)
        if (spec.obs_dim, spec.act_dim, spec.discrete) != (obs_dim, act_dim, False):
            raise SeqrlError(f"--dataset {dataset} has {spec.obs_dim} observation and {spec.act_dim} action "
                             f"dimensions; the transformers model {obs_dim} and {act_dim} (continuous)")
    else:
        mean = _vector(state_mean, obs_dim, "--state-mean") if state_mean else saved["state_mean"]
        std = _vector(state_std, obs_dim, "--state-std") if state_std else saved["state_std"]
        spec = DataSpec(obs_shape=[obs_dim], act_dim=act_dim, discrete=False, state_mean=list(mean),
                        state_std=list(std), env_id=saved.get("env_id"))
    spec = dataclasses.replace(spec, **unit, max_ep_len=int(hf_config["max_ep_len"]), env_id=env or spec.env_id)
    model = DecisionTransformer(dt_config_of(hf_config, int(context_len), float(return_scale)), spec)
    model.load_state_dict(seqrl_state_dict(load_tensors(directory / WEIGHTS_NAME), model))
    return model.eval()


def _vector(path: str, n: int, option: str) -> list[float]:
    """n numbers from a JSON list file or a whitespace-separated text file."""
    import numpy as np

    if not Path(path).is_file():
        raise SeqrlError(f"{option} {path} does not exist")
    text = Path(path).read_text()
    try:
        values = json.loads(text) if text.lstrip().startswith("[") else [float(x) for x in text.split()]
    except ValueError as e:
        raise SeqrlError(f"{option} {path}: not a JSON list or whitespace-separated numbers ({e})") from None
    values = np.asarray(values, dtype=np.float64).ravel()
    if len(values) != n or not np.isfinite(values).all():
        raise SeqrlError(f"{option} {path}: needs {n} finite numbers, got {len(values)}")
    return values.tolist()


def export_transformers(model_dir: str, out: str) -> Path:
    """Write a seqrl DT as a transformers DecisionTransformerModel directory (config.json, model.safetensors),
    with seqrl_normalization.json (state mean/std, return scale, context length, env) and a README beside
    it; the directory appears only once complete."""
    from seqrl.models.transformers_dt import to_transformers

    model = from_pretrained(model_dir)
    algo = algo_of(model)
    if algo != "dt":
        raise SeqrlError(f"transformers' DecisionTransformerModel is a Decision Transformer; {model_dir} is a {algo} "
                         "model")
    hf = to_transformers(model)  # refuses banded and discrete DTs
    target = Path(out)
    if target.exists():
        raise SeqrlError(f"{target} already exists; choose a new directory")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        hf.save_pretrained(tmp)
        spec = model.spec
        normalization = {"state_mean": spec.state_mean, "state_std": spec.state_std,
                         "return_scale": model.cfg.return_scale, "context_len": model.cfg.context_len,
                         "env_id": spec.env_id, "action_low": spec.action_low, "action_high": spec.action_high}
        (tmp / NORMALIZATION_NAME).write_text(json.dumps(normalization, indent=2))
        (tmp / "README.md").write_text(transformers_card(normalization))
        os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def transformers_card(n: dict[str, Any]) -> str:
    return "\n".join([
        "---", "library_name: transformers", "tags: [decision-transformer, reinforcement-learning, seqrl]", "---", "",
        f"# Decision Transformer for {n['env_id'] or 'an unnamed env'} (exported by seqrl)", "",
        "Load with `transformers.DecisionTransformerModel.from_pretrained(DIR)`. It takes states normalized "
        f"with the `state_mean` / `state_std` of `{NORMALIZATION_NAME}`, returns-to-go divided by "
        f"`return_scale` ({n['return_scale']:g}), actions in [-1, 1] units of the bounds saved there, and a window "
        f"of `context_len` ({n['context_len']}) steps; its `action_preds` are those unit actions.", "",
        "`seqrl eval DIR` reads the same file, so the directory also evaluates in seqrl as it is.", ""])


# ---------------------------------------------------------------- model card and push


def is_hub_dataset_id(source: str) -> bool:
    """A Hub dataset id (user/name or user/name:config), not a local path or a Minari id."""
    name = source.split(":")[0]
    return (name.count("/") == 1 and not Path(name).exists() and not name.startswith((".", "/"))
            and not name.endswith((".hdf5", ".h5", ".parquet")))


def observation_line(spec: DataSpec) -> str:
    """The card's sentence on the model's inputs."""
    actions = f"{spec.num_actions} discrete actions" if spec.discrete else f"{spec.act_dim} action dimensions"
    if spec.is_image:
        frames = f"stacks of {spec.frame_stack} " if spec.frame_stack > 1 else ""
        return (f"Image observations: {frames}uint8 frames of shape {tuple(spec.obs_shape)}, scaled to [0, 1] and "
                f"encoded by a convolutional network; {actions}; {spec.longest_episode} steps in the longest episode.")
    return (f"{spec.obs_dim} observation dimensions and {actions}; the model normalizes states with the data's mean "
            f"and standard deviation (in its config.json), {spec.longest_episode} steps in the longest episode.")


def model_card_text(config: dict[str, Any], eval_results: Optional[list[dict[str, Any]]], repo_id: str,
                    eval_name: Optional[str] = None) -> str:
    """README.md: YAML metadata from huggingface_hub's ModelCardData (library, tags, license, a Hub dataset,
    model-index from the evaluation) and a body with the evaluation, the data, the training options and
    usage. No local path appears in it."""
    from huggingface_hub import EvalResult, ModelCard, ModelCardData

    data = config.get("data", {})
    env_id = data.get("env_id") or "unknown"
    algo = config.get("algo", "dt")
    source = str(data.get("dataset", ""))
    datasets = [source.split(":")[0]] if source and is_hub_dataset_id(source) else None
    results = []
    best = max(eval_results, key=lambda r: r["mean_return"]) if eval_results else None
    if best is not None:
        args = {"target_return": best["target_return"], "episodes": best["episodes"],
                "max_episode_steps": best.get("max_episode_steps"), "seed": best.get("seed")}
        common = dict(task_type="reinforcement-learning", dataset_type=env_id, dataset_name=env_id, metric_args=args)
        results.append(EvalResult(metric_type="mean_reward", metric_name="mean_reward",
                                  metric_value=f"{best['mean_return']:.2f} +/- {best['std_return']:.2f}", **common))
        if best.get("normalized_score") is not None:
            results.append(EvalResult(metric_type="normalized_score", metric_name="normalized_score",
                                      metric_value=round(best["normalized_score"], 2), **common))
    card_data = ModelCardData(library_name="seqrl", license="apache-2.0", datasets=datasets,
                              tags=["reinforcement-learning", "offline-reinforcement-learning", *get_head(algo).tags,
                                    env_id, "seqrl"],
                              model_name=f"{algo}-{env_id}" if results else None, eval_results=results or None)
    shown = "a Hub dataset" if datasets else "a local dataset"
    lines = [f"# {algo.upper()} on {env_id}", "",
             f"A seqrl `{algo}` model trained offline on {f'`{datasets[0]}`' if datasets else shown}: "
             f"{data.get('return_min', 0):.1f} / {data.get('return_mean', 0):.1f} / {data.get('return_max', 0):.1f} "
             f"min / mean / max episode return.", "",
             "## Usage", "", "```bash", "pip install seqrl", f"seqrl eval {repo_id} --target R --episodes 10", "```",
             "",
             "```python", "from seqrl.hub import from_pretrained", "from seqrl.evaluation.evaluate import evaluate", "",
             f'model = from_pretrained("{repo_id}")',
             f'results = evaluate(model, "{env_id}", targets=[{data.get("return_max", 0):.0f}], episodes=10)', "```",
             ""]
    if eval_results:
        limit = best.get("max_episode_steps")
        lines += [f"## Evaluation{f' `{eval_name}`' if eval_name else ''}", "",
                  f"{best['episodes']} episodes per target (episode i reset with seed {best.get('seed', 0)} + i"
                  f"{f', at most {limit} steps' if limit else ''}), the target decremented by every reward:", "",
                  "| target | mean return | std | normalized | episodes |", "|---|---|---|---|---|"]
        for r in eval_results:
            ns = "" if r.get("normalized_score") is None else f"{r['normalized_score']:.1f}"
            lines.append(f"| {r['target_return']:g} | {r['mean_return']:.1f} | {r['std_return']:.1f} | {ns} | "
                         f"{r['episodes']} |")
        lines.append("")
    training = {k: v for k, v in config.get("training", {}).items() if k not in ("dataset", "out", "resume")}
    model_opts = config.get("model", {})
    lines += ["## Data", "",
              observation_line(DataSpec.from_dict(data)), "", "## Training", "",
              "| option | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in {**model_opts, **training}.items()], ""]
    return str(ModelCard(f"---\n{card_data.to_yaml()}\n---\n\n" + "\n".join(lines)))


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
                eval_name: Optional[str] = None, dry_run: Optional[str] = None,
                video: Optional[Path] = None) -> list[str]:
    """Upload config, weights, one saved evaluation (`eval_name`, default: the newest), a replay video (if
    given) and a generated card as one commit; returns the files sent. dry_run: write exactly those files
    into that new directory instead (no network)."""
    from huggingface_hub import CommitOperationAdd

    directory = resolve_model_dir(model_dir)
    config = read_json_object(directory / CONFIG_NAME)
    results_path = eval_run(directory, eval_name)
    results = read_json(results_path) if results_path is not None else None
    if results is not None and not (isinstance(results, list) and all(isinstance(r, dict) and "mean_return" in r
                                                                       for r in results)):
        raise SeqrlError(f"{results_path} is not a list of `seqrl eval` results")
    card = model_card_text(config, results, repo_id, results_path.stem if results_path else None).encode()
    ops = [CommitOperationAdd(path_in_repo=CONFIG_NAME, path_or_fileobj=str(directory / CONFIG_NAME)),
           CommitOperationAdd(path_in_repo=WEIGHTS_NAME, path_or_fileobj=str(directory / WEIGHTS_NAME)),
           CommitOperationAdd(path_in_repo="README.md", path_or_fileobj=card)]
    if results_path is not None:
        ops.append(CommitOperationAdd(path_in_repo=f"{EVALS_DIR}/{results_path.name}",
                                      path_or_fileobj=str(results_path)))
    if video is not None:
        ops.append(CommitOperationAdd(path_in_repo=REPLAY_NAME, path_or_fileobj=str(video)))
    return commit(ops, repo_id, "model", private, dry_run, api)


def commit(ops: list[Any], repo_id: str, repo_type: str, private: bool, dry_run: Optional[str],
           api: Any = None) -> list[str]:
    """Send `ops` to a Hub repo as one commit (creating the repo), or with dry_run write exactly those files
    into that new directory instead; -> the paths in the repo."""
    from huggingface_hub import HfApi

    if dry_run is not None:
        write_dry_run(Path(dry_run), ops)
        return [op.path_in_repo for op in ops]
    api = api or HfApi()
    try:
        api.create_repo(repo_id, repo_type=repo_type, exist_ok=True, private=private)
        api.create_commit(repo_id, repo_type=repo_type, operations=ops, commit_message=f"Upload seqrl {repo_type}")
    except Exception as e:  # network or auth failures
        reason = str(e).splitlines()[0] if str(e) else ""
        raise SeqrlError(f"push to {repo_type} {repo_id!r} failed: {type(e).__name__}: {reason}") from None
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


def push_dataset(source: str, repo_id: str, private: bool = False, dry_run: Optional[str] = None,
                 api: Any = None) -> list[str]:
    """Upload a dataset (any source seqrl reads) as a Hub dataset repo in seqrl's layout, with a card;
    dry_run: write those files into that new directory instead. -> the files."""
    from huggingface_hub import CommitOperationAdd

    from seqrl.data.importers import load_source
    from seqrl.data.sharing import hub_layout_files

    files = hub_layout_files(load_source(source), repo_id)
    return commit([CommitOperationAdd(path_in_repo=k, path_or_fileobj=v) for k, v in files.items()], repo_id,
                  "dataset", private, dry_run, api)
