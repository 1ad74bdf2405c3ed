"""Does the held-out action error track the rollout score? One training run with both, logged side by side.

`seqrl train --val-fraction F --log-every N --eval-every N` holds out a share of the episodes, logs the
head's val/action_mse on them and rolls the model out every N steps. This script runs that on a shared
dataset and reports, over the run's log points, the rank correlation (Spearman) of val/action_mse with
the normalized rollout score (negative: a lower held-out error goes with a higher score), and the rollout
score at the step the held-out error picks against the best and the last.

    python bench/val_signal.py --dataset hopper-medium-replay-v5 --head rvs-r --steps 10000 --every 1000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ROOT, dataset_path, machine, write_atomic  # noqa: E402
from quality import HEADS  # noqa: E402  (each head trains as bench/quality.py trains it)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of two equally long samples (ties get their mean rank)."""
    def ranks(x: np.ndarray) -> np.ndarray:
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x), dtype=float)
        for v in np.unique(x):  # mean rank of ties
            r[x == v] = r[x == v].mean()
        return r
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="hopper-medium-replay-v5")
    ap.add_argument("--head", default="rvs-r", choices=list(HEADS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--every", type=int, default=1000, help="log the held-out error and roll out every N steps")
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--episodes", type=int, default=5, help="episodes per periodic rollout")
    ap.add_argument("--target", type=float, default=None, help="rollout target (default: the data's best return)")
    ap.add_argument("--work", default=str(ROOT / "models" / "bench-val"))
    ap.add_argument("--json", default=str(RESULTS / "val_signal.json"))
    args = ap.parse_args()
    out = Path(args.work) / f"{args.dataset}-{args.head}-s{args.seed}-{args.steps}"
    target = [] if args.target is None else ["--eval-target", str(args.target)]
    command = [sys.executable, "-m", "seqrl", "train", "--dataset", str(dataset_path(args.dataset)), "--out", str(out),
               "--seed", str(args.seed), "--steps", str(args.steps), "--threads", "1", "--resume",
               "--val-fraction", str(args.val_fraction), "--log-every", str(args.every), "--eval-every",
               str(args.every), "--eval-episodes", str(args.episodes), "--checkpoint-every", str(args.every),
               *target, *HEADS[args.head]]
    r = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"val_signal.py: seqrl train failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    by_step: dict[int, dict] = {}
    for line in (out / "metrics.jsonl").read_text().splitlines():
        m = json.loads(line)
        by_step.setdefault(m["step"], {}).update(m)
    points = [{"step": s, "val_action_mse": m["val/action_mse"], "train_loss": m["loss"], "val_loss": m["val/loss"],
               "normalized_score": m["eval/normalized_score"]} for s, m in sorted(by_step.items())
              if "val/action_mse" in m and "eval/normalized_score" in m]
    if len(points) < 3:
        raise SystemExit(f"val_signal.py: only {len(points)} steps with both figures in {out / 'metrics.jsonl'}")
    err = np.array([p["val_action_mse"] for p in points])
    score = np.array([p["normalized_score"] for p in points])
    picked = points[int(err.argmin())]
    row = {"dataset": args.dataset, "head": args.head, "seed": args.seed, "steps": args.steps, "every": args.every,
           "val_fraction": args.val_fraction, "episodes": args.episodes, "points": points,
           "spearman_val_mse_vs_score": spearman(err, score),
           "score_at_lowest_val_mse": picked["normalized_score"], "step_of_lowest_val_mse": picked["step"],
           "best_score": float(score.max()), "last_score": float(score[-1]),
           "command": " ".join(["python", "bench/val_signal.py", *sys.argv[1:]])}
    path = Path(args.json)
    rows = json.loads(path.read_text())["rows"] if path.is_file() else []
    key = (args.dataset, args.head, args.seed, args.steps)
    rows = [x for x in rows if (x["dataset"], x["head"], x["seed"], x["steps"]) != key] + [row]
    write_atomic(path, json.dumps({"machine": machine(), "rows": rows}, indent=2))
    print(f"{args.head} on {args.dataset}: Spearman(val/action_mse, score) = {row['spearman_val_mse_vs_score']:+.2f} "
          f"over {len(points)} points; score at the lowest held-out error (step {picked['step']}) "
          f"{picked['normalized_score']:.1f}, best {row['best_score']:.1f}, last {row['last_score']:.1f}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
