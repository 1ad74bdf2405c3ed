"""`seqrl diagnose`: is return conditioning reliable on this env and data, and does relabelling fix it?

1. Calibration: a return-conditioned DT swept over commanded targets; achieved vs commanded, the oracle
   optimum where the env exposes P, a calibration error and the largest shortfall.
2. Luck in the data: how much of the return-to-go is chance (E[R | s, a] exact from counts for tabular
   data, regressed otherwise), how many top-return episodes beat their own (s, a) expectation, and which
   actions the top episodes over-represent.
3. Verdict, and the same sweep for DT trained on relabelled targets (ESPER, expected return).

calibration_error: mean over targets of |achieved - clip(target, worst, best)|, where [worst, best] is what
any policy can achieve in expectation (the oracle's min and max where P exists, else the data's return range).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from seqrl.config import DiagnoseConfig, TrainConfig, parse_json_object
from seqrl.data.episodes import Episodes
from seqrl.data.importers import load_source
from seqrl.diagnostics.oracle import oracle_return
from seqrl.diagnostics.relabel import expected_returns, luck_analysis, relabel
from seqrl.envs import env_max_steps, make_env
from seqrl.errors import SeqrlError
from seqrl.evaluation.collect import collect
from seqrl.evaluation.evaluate import evaluate
from seqrl.hub import from_pretrained
from seqrl.models.dt import DTConfig
from seqrl.training.trainer import fit

METHODS = ("naive", "esper", "expected")


# the small DT diagnose trains on each (relabelled) dataset: its context is capped by the longest episode
# and its return scale is the data's largest |return|
DIAGNOSE_DT = DTConfig(embed_dim=64, n_layer=2, n_head=1, dropout=0.1, context_len=10)
DIAGNOSE_TRAIN = dict(batch_size=128, lr=1e-3, weight_decay=1e-4)
DIAGNOSE_WARMUP = 50  # warmup steps, at most a fifth of --steps
MAX_EVAL_ENVS = 50


def _train_dt(data: Episodes, out: Path, steps: int, seed: int, source: str) -> Any:
    longest = int(data.lengths.max())
    scale = float(max(1.0, np.abs(data.returns).max()))
    model_cfg = dataclasses.replace(DIAGNOSE_DT, context_len=min(DIAGNOSE_DT.context_len, longest),
                                    return_scale=scale)
    cfg = TrainConfig(dataset=source, out=str(out), steps=steps, seed=seed,
                      warmup_steps=min(DIAGNOSE_WARMUP, steps // 5),
                      checkpoint_every=steps, log_every=max(1, steps // 4), **DIAGNOSE_TRAIN)
    if (out / "checkpoints").exists():
        shutil.rmtree(out)
    fit(cfg, model_cfg, data)
    return from_pretrained(str(out))


def _sweep(model: Any, env_id: str, env_kwargs: dict, targets: list[float], episodes: int, seed: int,
           lo: float, hi: float) -> dict[str, Any]:
    res = evaluate(model, env_id, targets, episodes=episodes, num_envs=min(MAX_EVAL_ENVS, episodes), seed=seed,
                   env_kwargs=env_kwargs, progress=True)
    mean = np.array([r["mean_return"] for r in res])
    ideal = np.clip(np.asarray(targets), lo, hi)
    return {"targets": list(map(float, targets)), "achieved_mean": mean.tolist(),
            "achieved_std": [r["std_return"] for r in res],
            "calibration_error": float(np.mean(np.abs(mean - ideal))),
            "largest_shortfall": float(np.max(ideal - mean)), "best_achieved": float(mean.max())}


def diagnose(cfg: DiagnoseConfig) -> dict[str, Any]:
    if not cfg.env:
        raise SeqrlError("--env is required")
    methods = [m for m in cfg.relabel.split(",") if m and m != "none"]
    for m in methods:
        if m not in ("esper", "expected"):
            raise SeqrlError(f"--relabel takes esper, expected or none; got {m!r}")
    env_kwargs = parse_json_object(cfg.env_kwargs, "--env-kwargs")
    env = make_env(cfg.env, env_kwargs)  # before anything is written: a bad env leaves no folder behind
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    horizon = cfg.horizon or env_max_steps(env)
    if cfg.dataset:
        data, source = load_source(cfg.dataset), cfg.dataset
    else:
        source = str(out / "data-random")
        if Path(source).exists():
            data = load_source(source)
        else:
            _, data = collect(cfg.env, "random", cfg.collect_episodes, source, seed=cfg.seed, num_envs=16,
                              env_kwargs=env_kwargs, progress=True)
    oracle = oracle_lo = None
    if hasattr(env.unwrapped, "P"):
        if horizon is None:
            raise SeqrlError(f"{cfg.env} has no time limit; pass --horizon for the oracle")
        oracle, oracle_lo = oracle_return(env, horizon), oracle_return(env, horizon, maximize=False)
    lo = oracle_lo if oracle_lo is not None else float(data.returns.min())
    hi = oracle if oracle is not None else float(data.returns.max())
    targets = list(cfg.targets) if cfg.targets else np.linspace(data.returns.min(), data.returns.max(), 7).tolist()

    exp = expected_returns(data, cfg.seed)
    luck = luck_analysis(data, exp)
    models = {"naive": from_pretrained(cfg.model) if cfg.model else _train_dt(data, out / "naive", cfg.steps,
                                                                              cfg.seed, source)}
    for m in methods:
        models[m] = _train_dt(relabel(data, m, cfg.seed), out / m, cfg.steps, cfg.seed, f"{source} ({m})")
    results = {name: _sweep(model, cfg.env, env_kwargs, targets, cfg.episodes, cfg.seed, lo, hi)
               for name, model in models.items()}
    report = {"env_id": cfg.env, "env_kwargs": env_kwargs, "dataset": source, "episodes_in_data": len(data),
              "data_return_min": float(data.returns.min()), "data_return_max": float(data.returns.max()),
              "oracle_return": oracle, "oracle_worst_return": oracle_lo, "horizon": horizon, "luck": luck,
              "methods": results}
    report["verdict"] = verdict(report)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(markdown(report))
    plot(report, out / "calibration.png")
    return report


def verdict(r: dict[str, Any]) -> str:
    naive = r["methods"]["naive"]
    t, a, s = naive["targets"][-1], naive["achieved_mean"][-1], naive["achieved_std"][-1]
    best = r["oracle_return"]
    span = max(1e-9, r["data_return_max"] - r["data_return_min"])
    ref = best if best is not None else r["data_return_max"]
    unreliable = naive["largest_shortfall"] > 0.1 * span
    lines = [("return conditioning is unreliable here" if unreliable else "return conditioning looks reliable here")
             + f": commanded {t:.2f}, achieved {a:.2f} +/- {s:.2f}"
             + (f" (optimal {best:.2f})" if best is not None else f" (data max {ref:.2f})")]
    luck = r["luck"]
    lines.append(f"{100 * luck['top_share_above_expectation']:.0f}% of episodes with return > "
                 f"{luck['top_return_threshold']:.2f} beat their own (s, a) expectation, i.e. got there by chance; "
                 f"chance explains {100 * luck['chance_share_of_rtg_variance']:.0f}% of the variance of returns-to-go")
    if "most_over_represented_action" in luck:
        k = luck["most_over_represented_action"]
        lines.append(f"action {k} is over-represented in top episodes ({100 * luck['action_share_top'][k]:.0f}% "
                     f"vs {100 * luck['action_share_all'][k]:.0f}% overall)")
    for m in ("esper", "expected"):
        if m in r["methods"]:
            x = r["methods"][m]
            share = f" ({100 * x['best_achieved'] / best:.0f}% of optimal)" if best not in (None, 0) else ""
            lines.append(f"{m}: best achieved {x['best_achieved']:.2f}{share}, calibration error "
                         f"{x['calibration_error']:.2f} (naive {naive['calibration_error']:.2f})")
    return "; ".join(lines[:1]) + ".\n" + "\n".join(f"- {x}" for x in lines[1:])


def markdown(r: dict[str, Any]) -> str:
    rows = ["| method | " + " | ".join(f"{t:.2f}" for t in r["methods"]["naive"]["targets"])
            + " | calibration error | best achieved |",
            "|---|" + "---|" * (len(r["methods"]["naive"]["targets"]) + 2)]
    for name, x in r["methods"].items():
        cells = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in zip(x["achieved_mean"], x["achieved_std"]))
        rows.append(f"| {name} | " + cells
                    + f" | {x['calibration_error']:.2f} | {x['best_achieved']:.2f} |")
    oracle = "n/a (no transition table)" if r["oracle_return"] is None else f"{r['oracle_return']:.3f}"
    return "\n".join([f"# Return-conditioning diagnosis: {r['env_id']}", "", r["verdict"], "",
                      f"Data: {r['dataset']} ({r['episodes_in_data']} episodes, returns {r['data_return_min']:.2f} "
                      f"to {r['data_return_max']:.2f}). Oracle optimum: {oracle}.", "",
                      "Achieved return (mean ± std) per commanded target:", "", *rows, "",
                      "![calibration](calibration.png)", ""])


def plot(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
    for name, x in r["methods"].items():
        m, s = np.array(x["achieved_mean"]), np.array(x["achieved_std"])
        ax.plot(x["targets"], m, "o-", label=f"{name} (cal. err {x['calibration_error']:.2f})")
        ax.fill_between(x["targets"], m - s, m + s, alpha=0.15)
    t = r["methods"]["naive"]["targets"]
    ax.plot([min(t), max(t)], [min(t), max(t)], "k--", lw=1, label="achieved = commanded")
    if r["oracle_return"] is not None:
        ax.axhline(r["oracle_return"], color="tab:green", ls=":", label=f"oracle {r['oracle_return']:.2f}")
    ax.set_xlabel("commanded return")
    ax.set_ylabel("achieved return")
    ax.set_title(r["env_id"])
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
