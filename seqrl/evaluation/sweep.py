"""Return-conditioning sweeps: targets x seeds -> tidy rows, CSV/JSON, and the achieved-vs-commanded plot.

Under `accelerate launch` the (target, seed) cells are split across processes and gathered on the main one.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from seqrl.data.spec import DataSpec
from seqrl.evaluation.evaluate import evaluate

ROW_KEYS = ("target", "seed", "mean", "std", "normalized_score", "episodes", "returns")
SWEEP_SEED_STRIDE = 1_000_003  # sweep seed s resets episode i with s * stride + i: no two cells share an episode


def sweep(model: torch.nn.Module, env_id: str, targets: list[float], seeds: list[int], episodes: int = 10,
          num_envs: int = 10, env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
          policy_options: Optional[dict[str, Any]] = None, progress: bool = False) -> list[dict[str, Any]]:
    """One row per (target, seed), sorted by target then seed; identical on every process."""
    from accelerate import PartialState
    from accelerate.utils import gather_object

    state = PartialState()
    cells = [(t, s) for t in targets for s in seeds]
    rows = []
    with state.split_between_processes(cells) as mine:
        for target, seed in mine:
            (res,) = evaluate(model, env_id, [target], episodes=episodes, num_envs=num_envs,
                              seed=seed * SWEEP_SEED_STRIDE, env_kwargs=env_kwargs, max_episode_steps=max_episode_steps,
                              policy_options=policy_options, progress=progress)
            rows.append({"target": float(target), "seed": int(seed), "mean": res["mean_return"],
                         "std": res["std_return"], "normalized_score": res["normalized_score"],
                         "episodes": episodes, "returns": res["returns"]})
    if state.num_processes > 1:
        rows = gather_object(rows)
    return sorted(rows, key=lambda r: (r["target"], r["seed"]))


def write_outputs(rows: list[dict[str, Any]], out_dir: Path, spec: DataSpec, title: str) -> list[Path]:
    """sweep.csv (returns as ';'-joined), sweep.json, sweep.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(ROW_KEYS)
        for r in rows:
            w.writerow([r["target"], r["seed"], r["mean"], r["std"],
                        "" if r["normalized_score"] is None else r["normalized_score"], r["episodes"],
                        ";".join(f"{x:.6g}" for x in r["returns"])])
    (out_dir / "sweep.json").write_text(json.dumps({"env_id": title, "data_return_min": spec.return_min,
                                                    "data_return_max": spec.return_max, "rows": rows}, indent=2))
    plot(rows, out_dir / "sweep.png", spec, title)
    return [out_dir / "sweep.csv", out_dir / "sweep.json", out_dir / "sweep.png"]


def plot(rows: list[dict[str, Any]], path: Path, spec: DataSpec, title: str) -> None:
    """Achieved vs commanded with the diagonal, the data's min/max return and a band over all episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = sorted({r["target"] for r in rows})
    per = [np.concatenate([r["returns"] for r in rows if r["target"] == t]) for t in targets]
    mean = np.array([p.mean() for p in per])
    std = np.array([p.std() for p in per])
    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
    ax.fill_between(targets, mean - std, mean + std, alpha=0.25, label="achieved ± std")
    ax.plot(targets, mean, "o-", label="achieved (mean)")
    lo, hi = min(targets + [spec.return_min]), max(targets + [spec.return_max])
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="achieved = commanded")
    ax.axhline(spec.return_max, color="tab:green", lw=1, ls=":", label=f"data max {spec.return_max:.0f}")
    ax.axhline(spec.return_min, color="tab:red", lw=1, ls=":", label=f"data min {spec.return_min:.0f}")
    ax.set_xlabel("commanded return")
    ax.set_ylabel("achieved return")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
