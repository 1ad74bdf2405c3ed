"""Quality on the shared Hopper datasets: train each head through the real CLI, evaluate, tabulate.

For each dataset x head x seed: `seqrl train` for a fixed step budget, then `seqrl eval` of the last model,
10 episodes at the paper's target (3600 for Hopper). Training also evaluates every steps/5 steps (10
episodes, other episode seeds): the best of those is the "best checkpoint" figure, picked on its own
episodes, so it is optimistic. Writes bench/results/quality.json (merged with earlier runs of other
datasets/heads) and prints normalized score mean +/- std over seeds, the wall time of each training and
its CPU time, which other runs sharing the cores do not inflate.

    python bench/quality.py --datasets hopper-medium-replay-v5 --heads dt rvs-r bc bc10 --seeds 0 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from threading import Lock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ROOT, dataset_path, merge_rows, train_minutes  # noqa: E402

# TT at a CPU budget: the paper's model, sequences of 5 transitions (the planner's window), batch 64, no attention
# dropout (lets CPU attention run fused)
TT_CPU = ["--algo", "tt", "--batch-size", "64", "--context-len", "5", "--attn-dropout", "0", "--warmup-steps", "300"]
HEADS = {  # head -> seqrl train options (besides --dataset/--out/--seed/--steps)
    "dt": ["--algo", "dt", "--warmup-steps", "1000", "--window-anchor", "start"],  # DT's default windows
    "dt-end": ["--algo", "dt", "--warmup-steps", "1000", "--window-anchor", "end"],
    # the paper's DT with an exponential moving average of the weights (evaluated and saved), or with the
    # learning rate decayed linearly to 0 at the last step: two recipes for a dependable last checkpoint
    "dt-ema": ["--algo", "dt", "--warmup-steps", "1000", "--window-anchor", "start", "--ema", "0.999"],
    "dt-lin": ["--algo", "dt", "--warmup-steps", "1000", "--window-anchor", "start", "--schedule", "linear"],
    # each token sees its last 20 steps (as in the paper's window) at every layer; 60-step windows hold the
    # 3 layers' reach, 22 of them about the paper's 64 x 20 steps per batch; evaluation streams a KV cache
    "dt-band": ["--algo", "dt", "--warmup-steps", "1000", "--window-anchor", "start", "--attention-band", "20",
                "--context-len", "60", "--batch-size", "22"],
    "rvs-r": ["--algo", "rvs-r"],
    # RvS-R evaluated (also periodically) at seqrl's default target, the best return in its training data
    # (TARGETS below): its outcome input, target / H, extrapolates linearly past the data's range
    "rvs-r-best": ["--algo", "rvs-r"],
    "bc": ["--algo", "bc"],
    "bc10": ["--algo", "bc", "--top-percent", "10"],
    "tt": TT_CPU,
    # the same with each token seeing one transition's worth of tokens (D) and no position embedding: the planner
    # streams it through a sliding key/value cache
    "tt-band": [*TT_CPU, "--attention-band", "1"],
}
TARGETS = {"rvs-r-best": None}  # head -> its own evaluation target (None: seqrl's default, the data's best return)
EVAL = {  # head -> extra seqrl eval options
    # a plan of 4 imagined steps after 1 real transition fits the 5-transition window: it never slides
    **dict.fromkeys(("tt", "tt-band"), ["--beam-width", "32", "--horizon", "4", "--plan-context", "1"]),
}


def run_logged(command: list[str], log: Path) -> float:
    """Run a seqrl command with its output in `log` (named after the subcommand); its CPU seconds (user +
    system), which, unlike the wall time, do not grow when other runs share the cores. Exits with the log's
    last line if it fails."""
    with open(log, "w") as f:
        proc = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)  # reaps the child, with its own resource usage
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        last = (log.read_text().strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"quality.py: seqrl {log.stem} exited {proc.returncode} ({log}): {last}")
    return usage.ru_utime + usage.ru_stime


def logged_train_seconds(metrics: Path) -> float:
    """Training wall time of a finished run from its metrics.jsonl (steps between log lines / steps_per_s)."""
    total, prev = 0.0, 0
    for line in metrics.read_text().splitlines():
        m = json.loads(line)
        if "steps_per_s" in m:
            total += (m["step"] - prev) / m["steps_per_s"]
            prev = m["step"]
    return total


def best_periodic(metrics: Path) -> tuple[float, int, int] | None:
    """(best normalized score, its step, number of evaluations) among the periodic evaluations in metrics.jsonl."""
    evals = [m for m in map(json.loads, metrics.read_text().splitlines()) if "eval/normalized_score" in m]
    if not evals:
        return None
    best = max(evals, key=lambda m: m["eval/normalized_score"])
    return best["eval/normalized_score"], best["step"], len(evals)


def run_one(dataset: str, head: str, seed: int, steps: int, episodes: int, target: float, work: Path) -> dict:
    out = work / f"{dataset}-{head}-s{seed}-{steps}"
    seqrl = [sys.executable, "-c", "import sys; from seqrl.cli import main; sys.exit(main(sys.argv[1:]))"]
    t0 = time.perf_counter()
    every = str(max(1000, steps // 5))
    # periodic evaluations (10 episodes at the target, on other episode seeds than the final one) give the
    # "best checkpoint" column; TT's beam search makes them too slow at this budget
    target = TARGETS.get(head, target)
    targeted = [] if target is None else ["--target", str(target)]
    periodic = [] if head.startswith("tt") else ["--eval-every", every, "--eval-episodes", str(episodes),
                                        *(["--eval-target", str(target)] if target is not None else [])]
    train_cpu = None
    if not (out / "checkpoints" / f"step-{steps}").is_dir():
        out.mkdir(parents=True, exist_ok=True)
        train_cpu = run_logged([*seqrl, "train", "--dataset", str(dataset_path(dataset)), "--out", str(out), "--seed",
                                str(seed), "--steps", str(steps), "--threads", "1", "--log-every", "1000",
                                "--checkpoint-every", every, "--resume", *periodic, *HEADS[head]], out / "train.log")
    train_s = time.perf_counter() - t0
    if train_s < 60:  # trained earlier (same options, e.g. by hand with `seqrl train`): time it from its log
        train_s, train_cpu = logged_train_seconds(out / "metrics.jsonl"), None
    t0 = time.perf_counter()
    run_logged([*seqrl, "eval", str(out), *targeted, "--episodes", str(episodes), "--seed", "0",
                "--threads", "1", "--json", str(out / "bench-eval.json"), *EVAL.get(head, [])], out / "eval.log")
    (res,) = json.loads((out / "bench-eval.json").read_text())
    row = {"dataset": dataset, "head": head, "seed": seed, "steps": steps, "target": res["target_return"],
           "mean_return": res["mean_return"], "std_return": res["std_return"],
           "normalized_score": res["normalized_score"], "episodes": episodes,
           "train_seconds": train_s, "eval_seconds": time.perf_counter() - t0}
    if train_cpu is not None:
        row["train_cpu_seconds"] = train_cpu
    best = best_periodic(out / "metrics.jsonl")
    if best:
        row["best_normalized_score"], row["best_step"], row["periodic_evals"] = best
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", nargs="+", default=["hopper-medium-replay-v5", "hopper-medium-expert-v5"])
    ap.add_argument("--heads", nargs="+", default=list(HEADS), choices=list(HEADS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps-dt", type=int, default=20_000, help="DT steps (the paper trains 100k)")
    ap.add_argument("--steps-mlp", type=int, default=10_000, help="RvS-R / BC steps")
    ap.add_argument("--steps-tt", type=int, default=6_000, help="TT steps (batch 64)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--target", type=float, default=3600.0)
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel, one thread each")
    ap.add_argument("--work", default=str(ROOT / "models" / "bench-quality"))
    ap.add_argument("--json", default=str(RESULTS / "quality.json"))
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    cells = [(d, h, s) for d in args.datasets for h in args.heads for s in args.seeds]
    steps = {h: args.steps_dt if h.startswith("dt") else args.steps_tt for h in HEADS if h.startswith(("dt", "tt"))}
    command = " ".join(["python", "bench/quality.py", *sys.argv[1:]])
    written = Lock()

    def run_and_record(cell: tuple[str, str, int]) -> dict:
        """One run, merged into the JSON as soon as it ends (a stopped bench keeps the runs it finished)."""
        row = run_one(cell[0], cell[1], cell[2], steps.get(cell[1], args.steps_mlp), args.episodes, args.target, work)
        row["command"] = command
        with written:
            merge_rows(args.json, [row])
        return row

    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(run_and_record, cells))
    print(f"{'dataset':<26} {'head':<6} {'steps':>6} {'seeds':>5} {'normalized':>16}  train min")
    for d in args.datasets:
        for h in args.heads:
            cell = [r for r in rows if r["dataset"] == d and r["head"] == h]
            ns = np.array([r["normalized_score"] for r in cell])
            print(f"{d:<26} {h:<6} {cell[0]['steps']:>6} {len(cell):>5} {ns.mean():>9.1f} +/- {ns.std():>4.1f}  "
                  f"{train_minutes(cell)}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
