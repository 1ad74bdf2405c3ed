"""Quality from pixels at a CPU budget: collect the CarRacing and Breakout datasets, train DT / BC / 10%BC on
them through the real CLI, evaluate the last model on fixed episode seeds, sweep DT's target.

Each dataset is `seqrl collect` with the scripted expert and a noise level (CarRacing: Gaussian std on the
actions; Breakout: probability of a random action), kept in --data and reused. Each (dataset, head, seed)
run is kept in --work and skipped when its model exists; results are merged into the JSON as each run ends.
The budgets are CPU-sized (1 seed, a few thousand steps, DT context 8): see the table's columns.

    python bench/pixel_quality.py [--only car-noise0.4] [--heads dt bc bc10] [--steps 1500] [--jobs 2]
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ROOT, merge_rows  # noqa: E402
from quality import logged_train_seconds  # noqa: E402

# name -> (env, policy, episodes, eval episode cap, DT's target, DT's return scale: CarRacing's returns are ~1000
# as MuJoCo's, so the gym setting; Breakout's raw game score, unscaled, as the DT paper's Atari code)
DATASETS = {
    "car-expert": ("seqrl/CarRacing-v0", "expert", 10, None, 900.0, 1000.0),
    "car-noise0.2": ("seqrl/CarRacing-v0", "expert:0.2", 10, None, 900.0, 1000.0),
    "car-noise0.4": ("seqrl/CarRacing-v0", "expert:0.4", 10, None, 900.0, 1000.0),
    "car-noise0.6": ("seqrl/CarRacing-v0", "expert:0.6", 10, None, 900.0, 1000.0),
    "car-noise0.8": ("seqrl/CarRacing-v0", "expert:0.8", 10, None, 900.0, 1000.0),
    "car-random": ("seqrl/CarRacing-v0", "random", 5, None, 900.0, 1000.0),
    "breakout-expert": ("seqrl/Breakout-v0", "expert", 40, 5000, 60.0, 1.0),
    "breakout-eps0.3": ("seqrl/Breakout-v0", "expert:0.3", 40, 5000, 60.0, 1.0),
    "breakout-random": ("seqrl/Breakout-v0", "random", 20, 5000, 60.0, 1.0),
}
TRAINED = ("car-expert", "car-noise0.4", "car-noise0.8", "breakout-eps0.3")  # the cells of the quality table
HEADS = {  # head -> seqrl train options (CPU-sized)
    "dt": ["--algo", "dt", "--context-len", "8", "--batch-size", "16", "--warmup-steps", "200", "--lr", "3e-4"],
    "bc": ["--algo", "bc", "--hidden-dim", "256", "--batch-size", "64"],
    "bc10": ["--algo", "bc", "--hidden-dim", "256", "--batch-size", "64", "--top-percent", "10"],
}
SEQRL = [sys.executable, "-c", "import sys; from seqrl.cli import main; sys.exit(main(sys.argv[1:]))"]


def run_logged(args: list[str], log: Path) -> float:
    """Run a seqrl command, output in `log`; its CPU seconds. Exits with the log's last line if it fails."""
    with open(log, "w") as f:
        proc = subprocess.Popen([*SEQRL, *args], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status):
        last = (log.read_text().strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"pixel_quality.py: seqrl {args[0]} failed ({log}): {last}")
    return usage.ru_utime + usage.ru_stime


def dataset(name: str, data: Path) -> Path:
    env, policy, episodes = DATASETS[name][:3]
    path = data / name
    if not path.is_dir():
        data.mkdir(parents=True, exist_ok=True)
        run_logged(["collect", "--env", env, "--policy", policy, "--episodes", str(episodes), "--num-envs", "4",
                    "--seed", "0", "--out", str(path)], data / f"{name}.log")
    return path


def write_dataset_table(data: Path, path: Path) -> None:
    """Returns and sizes of every dataset of DATASETS collected in `data` (merged into `path`)."""
    from seqrl.data.episodes import Episodes
    from seqrl.files import write_atomic

    table = json.loads(path.read_text()) if path.is_file() else {}
    for name, (env, policy, *_) in DATASETS.items():
        if (data / name).is_dir():
            episodes = Episodes.load(data / name)
            r = episodes.returns
            table[name] = {"env_id": env, "behaviour": policy, "episodes": len(episodes),
                           "transitions": int(episodes.lengths.sum()), "return_mean": float(r.mean()),
                           "return_std": float(r.std()), "return_min": float(r.min()), "return_max": float(r.max()),
                           "bytes": sum(f.stat().st_size for f in (data / name).rglob("*") if f.is_file())}
    write_atomic(path, json.dumps(table, indent=2))


def run_one(name: str, head: str, seed: int, steps: int, episodes: int, data: Path, work: Path) -> dict:
    path = dataset(name, data)
    out = work / f"{name}-{head}-s{seed}-{steps}"
    cap = DATASETS[name][3]
    scale = ["--return-scale", str(DATASETS[name][5])] if head == "dt" else []
    limit = ["--max-episode-steps", str(cap)] if cap else []
    t0 = time.perf_counter()
    train_cpu = None
    if not (out / "config.json").is_file() or json.loads((out / "config.json").read_text())["training"].get(
            "trained_steps") != steps:
        train_cpu = run_logged(["train", "--dataset", str(path), "--out", str(out), "--seed", str(seed), "--steps",
                                str(steps), "--threads", "1", "--log-every", "100", "--checkpoint-every", str(steps),
                                "--resume", *HEADS[head], *scale], work / f"{out.name}.train.log")
    train_s = time.perf_counter() - t0 if train_cpu is not None else logged_train_seconds(out / "metrics.jsonl")
    target = DATASETS[name][4] if head == "dt" else 0.0
    t0 = time.perf_counter()
    run_logged(["eval", str(out), "--target", str(target), "--episodes", str(episodes), "--seed", "1000",
                "--threads", "1", "--num-envs", "5", "--json", str(out / "bench-eval.json"), *limit],
               work / f"{out.name}.eval.log")
    (res,) = json.loads((out / "bench-eval.json").read_text())
    summary = json.loads((path / "metadata.json").read_text())
    return {"dataset": name, "env_id": DATASETS[name][0], "behaviour": DATASETS[name][1], "head": head,
            "seed": seed, "steps": steps, "target": target, "mean_return": res["mean_return"],
            "std_return": res["std_return"], "returns": res["returns"],
            "normalized_score": res.get("normalized_score"), "episodes": episodes, "train_seconds": train_s,
            "train_cpu_seconds": train_cpu,
            "eval_seconds": time.perf_counter() - t0, "data_source": summary.get("source")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=list(TRAINED), choices=list(DATASETS))
    ap.add_argument("--heads", nargs="+", default=list(HEADS), choices=list(HEADS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes (fixed seeds 1000...)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--data", default=str(ROOT / "data" / "bench-pixels"))
    ap.add_argument("--work", default=str(ROOT / "models" / "bench-pixels"))
    ap.add_argument("--json", default=str(RESULTS / "pixel_quality.json"))
    ap.add_argument("--datasets-json", default=str(RESULTS / "pixel_datasets.json"))
    args = ap.parse_args()
    data, work = Path(args.data), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    for name in args.only:  # collect first, one at a time (the runs below share the datasets)
        dataset(name, data)
    write_dataset_table(data, Path(args.datasets_json))
    cells = [(d, h, s) for d in args.only for h in args.heads for s in args.seeds
             if not (h == "bc10" and DATASETS[d][0] != "seqrl/CarRacing-v0")]
    written = Lock()

    def run_and_record(cell: tuple[str, str, int]) -> dict:
        row = run_one(*cell, args.steps, args.episodes, data, work)
        row["command"] = " ".join(["python", "bench/pixel_quality.py", *sys.argv[1:]])
        with written:
            merge_rows(args.json, [row])
        print(f"{row['dataset']:<16} {row['head']:<5} seed {row['seed']}: {row['mean_return']:8.1f} +/- "
              f"{row['std_return']:6.1f}  (train {row['train_seconds'] / 60:.0f} min)", flush=True)
        return row

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(run_and_record, cells))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
