"""Kill a training run with SIGKILL at random moments, resume it, and compare with an uninterrupted run.

Each trial starts `seqrl train` on a small synthetic dataset with a checkpoint at every step (so a good
share of the run is spent writing checkpoints and removing old ones), waits until training has begun,
kills it after a random delay, checks that every visible checkpoint directory is complete, records the
hidden leftovers the kill left (a half-written checkpoint, a half-removed one, a model save), and resumes
(some trials are killed a second time). A trial passes when the finished run's model and last checkpoint
(weights, optimizer tensors and settings, RNG, sampler state) equal the uninterrupted run's bit for bit.

    python bench/kill_resume.py --trials 20 --json bench/results/kill_resume.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import machine, write_json  # noqa: E402

from seqrl.data.episodes import Episodes  # noqa: E402
from seqrl.files import load_tensors  # noqa: E402
from seqrl.training.checkpoints import OLD_PREFIX, TMP_PREFIX  # noqa: E402

STEPS = 30
CHECKPOINT_FILES = {"config.json", "model.safetensors", "optimizer.safetensors", "optimizer.json",
                    "rng-0.safetensors", "state.json"}
TRAIN = ["--steps", str(STEPS), "--checkpoint-every", "1", "--keep-checkpoints", "2", "--log-every", "1",
         "--embed-dim", "32", "--n-layer", "2", "--context-len", "8", "--batch-size", "16", "--warmup-steps", "5",
         "--threads", "1", "--seed", "7"]


def make_dataset(path: Path) -> None:
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(40):
        n = int(rng.integers(10, 60))
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        (term if i % 2 else trunc)[-1] = True
        episodes.append({"observations": rng.normal(size=(n, 6)).astype(np.float32),
                         "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                         "rewards": rng.normal(size=n).astype(np.float32), "terminations": term, "truncations": trunc})
    Episodes(episodes, {"action_space": {"type": "Box", "shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0]}}
             ).save(path)


def command(data: Path, out: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "seqrl", "train", "--dataset", str(data), "--out", str(out), *TRAIN,
            *(["--resume"] if resume else [])]


def run_to_end(data: Path, out: Path, resume: bool) -> None:
    r = subprocess.run(command(data, out, resume), capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"training failed: {r.stderr.strip().splitlines()[-1]}")


def kill_during(data: Path, out: Path, resume: bool, delay: float, at: str = "") -> bool:
    """Start a run, wait until it trains (its metrics file grows), then SIGKILL it `delay` s later, or, with
    `at` (a hidden-name prefix), the moment such a directory appears (busy polling); -> killed."""
    proc = subprocess.Popen(command(data, out, resume), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=ENV)
    marker = out / "metrics.jsonl"
    start_size = marker.stat().st_size if marker.exists() else -1
    while proc.poll() is None and not (marker.exists() and marker.stat().st_size != start_size):
        time.sleep(0.002)
    if at:
        root = out / "checkpoints"
        while proc.poll() is None and not (root.is_dir() and any(p.name.startswith(at) for p in os.scandir(root))):
            pass
    else:
        time.sleep(delay)
    if proc.poll() is not None:
        return False
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return True


def leftovers(out: Path) -> list[str]:
    found = [p.name for p in (out / "checkpoints").glob(".*")] if (out / "checkpoints").is_dir() else []
    return sorted(found + [p.name for p in out.glob(".save-*")])


def incomplete_checkpoints(out: Path) -> list[str]:
    root = out / "checkpoints"
    if not root.is_dir():
        return []
    return [p.name for p in root.iterdir() if p.name.startswith("step-")
            and {f.name for f in p.iterdir()} != CHECKPOINT_FILES]


def final_state(out: Path) -> dict[str, object]:
    last = out / "checkpoints" / f"step-{STEPS}"
    tensors = {f"model/{k}": v for k, v in load_tensors(out / "model.safetensors").items()}
    for name in ("model.safetensors", "optimizer.safetensors", "rng-0.safetensors"):
        tensors.update({f"{name}/{k}": v for k, v in load_tensors(last / name).items()})
    return {"tensors": tensors, "optimizer": json.loads((last / "optimizer.json").read_text()),
            "scheduler": json.loads((last / "state.json").read_text())["scheduler"]}


def identical(a: dict, b: dict) -> bool:
    import torch

    return (a["tensors"].keys() == b["tensors"].keys()
            and all(torch.equal(a["tensors"][k], b["tensors"][k]) for k in a["tensors"])
            and a["optimizer"] == b["optimizer"] and a["scheduler"] == b["scheduler"])


ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = root / "data"
        make_dataset(data)
        t0 = time.perf_counter()
        run_to_end(data, root / "reference", resume=False)
        reference = final_state(root / "reference")
        train_seconds = time.perf_counter() - t0
        # how long the training loop itself runs (the process's wall time less its start-up)
        loop = json.loads((root / "reference" / "metrics.jsonl").read_text().splitlines()[-1])
        loop_seconds = STEPS / loop["steps_per_s"] if loop.get("steps_per_s") else train_seconds / 2
        trials = []
        for i in range(args.trials):
            out = root / f"trial-{i}"
            kills, seen, bad_dirs = 0, [], []
            # every third trial is killed twice; trials 1, 5, 9, ... at the start of an old checkpoint's removal,
            # 2, 6, 10, ... at the start of a checkpoint's write, the others at a random moment
            at = {1: OLD_PREFIX, 2: TMP_PREFIX}.get(i % 4, "")
            for attempt in range(2 if i % 3 == 0 else 1):
                if kill_during(data, out, resume=attempt > 0, delay=rng.uniform(0, loop_seconds), at=at):
                    kills += 1
                    seen += leftovers(out)
                    bad_dirs += incomplete_checkpoints(out)
            run_to_end(data, out, resume=True)
            same = identical(final_state(out), reference)
            trials.append({"trial": i, "kills": kills, "leftovers_seen": seen, "incomplete_visible": bad_dirs,
                           "identical": same})
            print(f"trial {i}: {kills} kill(s), leftovers {seen or '-'}, incomplete step-N {bad_dirs or '-'}, "
                  f"{'identical' if same else 'DIFFERENT'}", flush=True)
    ok = sum(t["identical"] and not t["incomplete_visible"] for t in trials)
    kinds = {"half-written checkpoint": ".tmp-step-", "half-removed checkpoint": ".old-step-", "model save": ".save-"}
    caught = {k: sum(any(s.startswith(p) for s in t["leftovers_seen"]) for t in trials) for k, p in kinds.items()}
    print(f"{ok}/{len(trials)} resumed runs identical to the uninterrupted one with no incomplete step-N; "
          f"{sum(t['kills'] for t in trials)} kills; trials whose kill left a " +
          ", ".join(f"{k}: {v}" for k, v in caught.items()))
    write_json(args.json, {"machine": machine(), "trials": trials, "identical": ok, "total": len(trials),
                           "kills": sum(t["kills"] for t in trials), "leftover_kinds": caught,
                           "steps": STEPS, "command": " ".join(["python", "bench/kill_resume.py", *sys.argv[1:]])})
    if ok != len(trials):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
