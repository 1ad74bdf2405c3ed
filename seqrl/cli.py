"""`seqrl train|eval|collect|data info|push`: thin commands over the package.

Every user mistake ends as one line `seqrl: error: ...` on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from seqrl.config import (
    CollectConfig,
    DiagnoseConfig,
    EvalConfig,
    OneLineParser,
    RolloutConfig,
    SweepConfig,
    TrainConfig,
    add_dataclass_args,
    config_from_args,
    finite_float,
    given_options,
    parse_json_object,
)
from seqrl.errors import SeqrlError
from seqrl.files import check_file_target, write_atomic


def cmd_train(argv: Sequence[str], prog: str) -> int:
    from seqrl.heads import HEADS, get_head

    pre = OneLineParser(prog=prog, add_help=False)
    pre.add_argument("--algo", default=TrainConfig.algo)
    known, _ = pre.parse_known_args(argv)
    head = get_head(known.algo)
    parser = OneLineParser(prog=prog, description=f"Train a seqrl head offline ({', '.join(HEADS)}).")
    add_dataclass_args(parser, TrainConfig, defaults=head.train_defaults)
    group = parser.add_argument_group(f"{known.algo} model options")
    add_dataclass_args(group, head.config_cls, exclude=tuple(head.settings))  # type: ignore[arg-type]
    ns = parser.parse_args(argv)
    cfg = config_from_args(TrainConfig, ns)
    from seqrl.heads import model_config

    model_cfg = model_config(known.algo, **vars(config_from_args(head.config_cls, ns, exclude=tuple(head.settings))))
    from seqrl.training.trainer import fit

    started = time.perf_counter()
    out = fit(cfg, model_cfg)
    from accelerate import PartialState

    if PartialState().is_main_process:
        losses = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if '"loss"' in line]
        final = f", final loss {losses[-1]['loss']:.4g}" if losses else ""
        print(f"trained {cfg.steps} steps in {time.perf_counter() - started:.0f} s{final}; model saved to {out} "
              "(config.json + model.safetensors)")
    return 0


def add_policy_args(parser: argparse.ArgumentParser) -> list[type]:
    """Each head's evaluation options (TT's planner, RvS-R's --hold-target, RvS-G's --goal), in one group."""
    from seqrl.heads import policy_option_classes

    classes = policy_option_classes()
    group = parser.add_argument_group("head-specific options (checked against the model's head)")
    for cls in classes:
        add_dataclass_args(group, cls, overrides=True)  # type: ignore[arg-type]
    return classes


def cmd_eval(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Roll a saved model out in its env at one or more target returns.")
    add_dataclass_args(parser, EvalConfig, positional=("model",))
    option_classes = add_policy_args(parser)
    ns = parser.parse_args(argv)
    cfg = config_from_args(EvalConfig, ns)
    if cfg.video:
        # headless MuJoCo rendering; the default GLFW backend aborts the process on a machine without a display
        os.environ.setdefault("MUJOCO_GL", "egl")
    from seqrl.evaluation.evaluate import evaluate, format_table
    from seqrl.hub import EVALS_DIR

    outputs = [Path(cfg.json)] if cfg.json else []
    if cfg.save_eval is not None:
        if not Path(cfg.model).is_dir():
            raise SeqrlError("--save-eval needs a local model directory (MODEL is a Hub repo id); use --json")
        if not cfg.save_eval or "/" in cfg.save_eval or cfg.save_eval.startswith("."):
            raise SeqrlError(f"--save-eval takes a plain name (no '/', not starting with '.'); got {cfg.save_eval!r}")
        outputs.append(Path(cfg.model) / EVALS_DIR / f"{cfg.save_eval}.json")
    for path in outputs:  # before the rollout, not after it
        check_file_target(path)
    model, env_id, env_kwargs = _rollout_setup(cfg, [cfg.seed])
    targets = list(cfg.target) + [denormalize(s, model.spec) for s in cfg.target_normalized]
    targets = targets or [model.spec.return_max]
    results = evaluate(model, env_id, targets, episodes=cfg.episodes, num_envs=cfg.num_envs, seed=cfg.seed,
                       env_kwargs=env_kwargs, max_episode_steps=cfg.max_episode_steps, video_dir=cfg.video,
                       policy_options=given_options(option_classes, ns), progress=True)
    print(format_table(results))
    text = json.dumps(results, indent=2)
    for path in outputs:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, text)
        print(f"wrote {path}")
    return 0


def check_rollout_counts(episodes: int, num_envs: int, seeds: Sequence[int], threads: int,
                         max_episode_steps: Optional[int]) -> None:
    """One-line errors for counts a rollout cannot use."""
    if episodes <= 0 or num_envs <= 0:
        raise SeqrlError(f"--episodes and --num-envs must be > 0; got {episodes} and {num_envs}")
    if any(s < 0 for s in seeds):
        raise SeqrlError(f"seeds must be >= 0 (gymnasium resets take non-negative seeds); got {list(seeds)}")
    if threads < 0:
        raise SeqrlError(f"--threads must be >= 0 (0: torch's default); got {threads}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise SeqrlError(f"--max-episode-steps must be >= 1 (leave it out for the env's own limit); "
                         f"got {max_episode_steps}")


def _rollout_setup(cfg: RolloutConfig, seeds: Sequence[int]) -> tuple:
    """Checks (`seeds`: the evaluation seeds), threads, the model, and its env id and kwargs (the model's own
    unless --env is given)."""
    check_rollout_counts(cfg.episodes, cfg.num_envs, seeds, cfg.threads, cfg.max_episode_steps)
    env_kwargs = parse_json_object(cfg.env_kwargs, "--env-kwargs")
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    from seqrl.hub import TRANSFORMERS_OPTIONS, from_pretrained

    model = from_pretrained(cfg.model, revision=cfg.revision, env=cfg.env,
                            **{k: getattr(cfg, k) for k in TRANSFORMERS_OPTIONS})
    env_id = cfg.env or model.spec.env_id
    if not env_id:
        raise SeqrlError("the model does not record its env; pass --env")
    if cfg.env is None and not env_kwargs:
        env_kwargs = model.spec.env_kwargs
    return model, env_id, env_kwargs


def cmd_sweep(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Evaluate a model over many target returns: CSV, JSON and a plot.")
    add_dataclass_args(parser, SweepConfig, positional=("model",))
    option_classes = add_policy_args(parser)
    ns = parser.parse_args(argv)
    cfg = config_from_args(SweepConfig, ns)
    if bool(cfg.targets) == bool(cfg.target_range):
        raise SeqrlError("give exactly one of --targets or --target-range")
    if cfg.target_range:
        lo, hi, n = cfg.target_range
        if n < 2 or n != int(n):
            raise SeqrlError(f"--target-range N must be an integer >= 2; got {n}")
        targets = [float(x) for x in np.linspace(lo, hi, int(n))]
    else:
        targets = list(cfg.targets)
    from accelerate import PartialState

    from seqrl.evaluation.sweep import sweep, write_outputs
    from seqrl.hub import resolve_model_dir

    model, env_id, env_kwargs = _rollout_setup(cfg, cfg.seeds)
    rows = sweep(model, env_id, targets, list(cfg.seeds), cfg.episodes, cfg.num_envs, env_kwargs,
                 cfg.max_episode_steps, given_options(option_classes, ns), progress=True)
    if PartialState().is_main_process:
        if not cfg.out and not Path(cfg.model).is_dir():
            raise SeqrlError("--out is required when MODEL is a Hub repo id")
        out = Path(cfg.out) if cfg.out else resolve_model_dir(cfg.model) / "sweep"
        paths = write_outputs(rows, out, model.spec, env_id)
        print(f"{'target':>10} {'mean':>10} {'std':>8} {'normalized':>10}  (over seeds {list(cfg.seeds)})")
        for t in targets:
            cell = [r for r in rows if r["target"] == t]
            rets = np.concatenate([r["returns"] for r in cell])
            ns = cell[0]["normalized_score"]
            norm = "-" if ns is None else f"{np.mean([r['normalized_score'] for r in cell]):.1f}"
            print(f"{t:>10.1f} {rets.mean():>10.1f} {rets.std():>8.1f} {norm:>10}")
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def cmd_diagnose(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Diagnose return conditioning on an env and dataset; compare fixes.")
    add_dataclass_args(parser, DiagnoseConfig)
    cfg = config_from_args(DiagnoseConfig, parser.parse_args(argv))
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    from seqrl.diagnostics.report import diagnose

    report = diagnose(cfg)
    print(report["verdict"])
    print(f"wrote {Path(cfg.out) / 'report.json'}, report.md, calibration.png")
    return 0


def cmd_collect(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Make a dataset by rolling out a behaviour policy.")
    add_dataclass_args(parser, CollectConfig)
    cfg = config_from_args(CollectConfig, parser.parse_args(argv))
    if not cfg.env:
        raise SeqrlError("--env is required")
    check_rollout_counts(cfg.episodes, cfg.num_envs, [cfg.seed], 0, cfg.max_episode_steps)
    from seqrl.evaluation.collect import collect

    path, data = collect(cfg.env, cfg.policy, cfg.episodes, cfg.out or None, cfg.seed, cfg.num_envs,
                         parse_json_object(cfg.env_kwargs, "--env-kwargs"), cfg.target, cfg.max_episode_steps,
                         cfg.expert_gain, progress=True)
    print(f"wrote {path}")
    _print_summary(data.summary())
    return 0


def cmd_data(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Dataset tools.")
    sub = parser.add_subparsers(dest="action", required=True, parser_class=OneLineParser)
    info = sub.add_parser("info", help="Episodes, transitions, return statistics of a dataset.")
    info.add_argument("src", help="Any dataset source seqrl train accepts.")
    info.add_argument("--env", default=None, help="Env id where the data does not record it.")
    info.add_argument("--json", action="store_true", help="Print JSON instead of a table.")
    merge = sub.add_parser("merge", help="Concatenate datasets of one env into a new seqrl dataset.")
    merge.add_argument("srcs", nargs="+", help="Dataset sources.")
    merge.add_argument("--out", required=True, help="Output dataset directory.")
    push = sub.add_parser("push", help="Upload a dataset to the Hub (Parquet in seqrl's schema, with a card).")
    push.add_argument("src", help="Any dataset source seqrl train accepts.")
    push.add_argument("--repo-id", required=True, help="user/name of the Hub dataset repo.")
    push.add_argument("--private", action="store_true", help="Create the repo as private.")
    push.add_argument("--dry-run", default=None, metavar="DIR",
                      help="Write exactly the files that would be uploaded into the new directory DIR; no network.")
    export = sub.add_parser("export", help="Write a dataset in another library's format.")
    export.add_argument("src", help="Any dataset source seqrl train accepts.")
    export.add_argument("--format", required=True, choices=["minari"], help="The target format.")
    export.add_argument("--dataset-id", required=True, help="The new dataset's id, e.g. seqrl/reacher/expert-v0.")
    ns = parser.parse_args(argv)
    if ns.action == "push":
        from seqrl.hub import push_dataset

        files = push_dataset(ns.src, ns.repo_id, ns.private, ns.dry_run)
        where = ns.dry_run if ns.dry_run else f"https://huggingface.co/datasets/{ns.repo_id}"
        print(f"wrote {', '.join(files)} to {where}" + (" (dry run: nothing uploaded)" if ns.dry_run else ""))
        return 0
    if ns.action == "export":
        from seqrl.data.importers import load_source
        from seqrl.data.sharing import export_minari

        ds = export_minari(load_source(ns.src), ns.dataset_id)
        print(f"wrote Minari dataset {ns.dataset_id} ({ds.total_episodes} episodes, {ds.total_steps} steps)")
        return 0
    from seqrl.data.importers import load_source

    if ns.action == "merge":
        from seqrl.data.episodes import merge_episodes

        merged = merge_episodes([load_source(s) for s in ns.srcs])
        merged.save(ns.out)
        print(f"wrote {ns.out}")
        _print_summary(merged.summary())
        return 0
    summary = load_source(ns.src, ns.env).summary()
    if ns.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0


def cmd_push(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Upload a saved model with a generated model card to the Hub "
                                                  "(evaluating it first and recording a replay when asked).")
    parser.add_argument("model", help="A saved model directory.")
    parser.add_argument("--repo-id", required=True, help="user/name on the Hugging Face Hub.")
    parser.add_argument("--private", action="store_true", help="Create the repo as private.")
    parser.add_argument("--eval", default=None, dest="eval_name",
                        help="The saved evaluation (MODEL/evals/NAME.json) the card reports (default: the newest).")
    parser.add_argument("--target", type=finite_float, action="append", default=[],
                        help="Evaluate at this target first (repeatable); the results are saved as "
                             f"MODEL/evals/{PUSH_EVAL}.json and shown on the card.")
    parser.add_argument("--episodes", type=int, default=10, help="Episodes per target when evaluating (default: 10).")
    parser.add_argument("--num-envs", type=int, default=10, help="Envs stepped together when evaluating.")
    parser.add_argument("--video", action="store_true",
                        help="Record the best target's first episode as replay.mp4 (needs --target and a renderer).")
    parser.add_argument("--dry-run", default=None, metavar="DIR",
                        help="Write exactly the files that would be uploaded into the new directory DIR; no network.")
    ns = parser.parse_args(argv)
    if ns.video and not ns.target:
        raise SeqrlError("--video records an evaluation: give --target R")
    if ns.dry_run and Path(ns.dry_run).exists():
        raise SeqrlError(f"--dry-run {ns.dry_run} already exists; choose a new directory")
    check_rollout_counts(ns.episodes, ns.num_envs, [0], 0, None)
    from seqrl.hub import push_to_hub

    eval_name, video = ns.eval_name, None
    with tempfile.TemporaryDirectory() as tmp:
        if ns.target:
            eval_name, video = evaluate_for_push(ns, Path(tmp))
        files = push_to_hub(ns.model, ns.repo_id, ns.private, eval_name=eval_name, dry_run=ns.dry_run, video=video)
    if ns.dry_run:
        print(f"wrote {', '.join(files)} to {ns.dry_run} (dry run: nothing uploaded)")
    else:
        print(f"pushed {', '.join(files)} to https://huggingface.co/{ns.repo_id}")
    return 0


PUSH_EVAL = "push"


def evaluate_for_push(ns: argparse.Namespace, tmp: Path) -> tuple[str, Optional[Path]]:
    """Evaluate a local model at --target, save it as MODEL/evals/push.json; -> (its name, the replay or None)."""
    from seqrl.evaluation.evaluate import evaluate
    from seqrl.hub import EVALS_DIR, from_pretrained

    if not Path(ns.model).is_dir():
        raise SeqrlError("--target evaluates a local model directory; MODEL is a Hub repo id")
    if ns.video:
        os.environ.setdefault("MUJOCO_GL", "egl")
    model = from_pretrained(ns.model)
    if not model.spec.env_id:
        raise SeqrlError("the model does not record its env, so it cannot be evaluated for the card")
    results = evaluate(model, model.spec.env_id, list(ns.target), episodes=ns.episodes, num_envs=ns.num_envs,
                       env_kwargs=model.spec.env_kwargs, video_dir=str(tmp) if ns.video else None, progress=True)
    path = Path(ns.model) / EVALS_DIR / f"{PUSH_EVAL}.json"
    path.parent.mkdir(exist_ok=True)
    write_atomic(path, json.dumps(results, indent=2))
    best = max(results, key=lambda r: r["mean_return"])
    replay = tmp / f"target-{best['target_return']:g}.mp4"
    return PUSH_EVAL, replay if replay.is_file() else None


def cmd_export(argv: Sequence[str], prog: str) -> int:
    parser = OneLineParser(prog=prog, description="Write a seqrl model in another library's format.")
    sub = parser.add_subparsers(dest="format", required=True, parser_class=OneLineParser)
    hf = sub.add_parser("hf", help="A DT as a transformers DecisionTransformerModel directory.")
    hf.add_argument("model", help="A saved seqrl DT (continuous actions, no --attention-band).")
    hf.add_argument("out", help="The new directory to write.")
    ns = parser.parse_args(argv)
    from seqrl.hub import export_transformers

    print(f"wrote {export_transformers(ns.model, ns.out)} (transformers DecisionTransformerModel + "
          "seqrl_normalization.json)")
    return 0


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "sweep": cmd_sweep, "collect": cmd_collect, "data": cmd_data,
            "diagnose": cmd_diagnose, "push": cmd_push, "export": cmd_export}


def denormalize(score: float, spec) -> float:
    """Normalized score -> raw return, from the model's reference returns."""
    if spec.ref_min_return is None or spec.ref_max_return is None:
        raise SeqrlError("--target-normalized needs reference returns, which this model's data does not have")
    return spec.ref_min_return + score / 100.0 * (spec.ref_max_return - spec.ref_min_return)


def _print_summary(s: dict) -> None:
    for k, v in s.items():
        print(f"{k:>20}  {v if not isinstance(v, float) else f'{v:.2f}'}")


def main(argv: Optional[Sequence[str]] = None, prog: str = "seqrl") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        usage = f"usage: {prog} {{{','.join(COMMANDS)}}} ... (see {prog} COMMAND --help)"
        if argv and argv[0] not in ("-h", "--help"):
            print(f"{prog}: error: unknown command {argv[0]!r}; {usage}", file=sys.stderr)
            return 2
        print(usage)
        return 0 if argv else 2
    try:
        return COMMANDS[argv[0]](argv[1:], f"{prog} {argv[0]}")
    except SeqrlError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # unwritable --out, a directory where a file should go, ...
        print(f"{prog}: error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """Console script `seqrl`."""
    sys.exit(main())


if __name__ == "__main__":
    entry()
