"""Window sampler throughput on the largest shared dataset, and its share of a DT training step.

    python bench/sampler_throughput.py [--dataset hopper-medium-expert-v5] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import dataset_path, machine, median_rate, peak_rss_mb, write_json  # noqa: E402

from seqrl.data.importers import load_source  # noqa: E402
from seqrl.data.spec import DataSpec  # noqa: E402
from seqrl.data.windows import FlatEpisodes, WindowSampler  # noqa: E402
from seqrl.models.dt import DecisionTransformer, DTConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="hopper-medium-expert-v5")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    data = load_source(str(dataset_path(args.dataset)))
    flat = FlatEpisodes(data)
    load_s = time.perf_counter() - t0
    cfg = DTConfig()
    sampler = WindowSampler(flat, cfg.context_len, args.batch_size, seed=0)

    def sample() -> int:
        for _ in range(200):
            sampler.sample()
        return 200

    sample()
    rate, _ = median_rate(sample, 5)
    model = DecisionTransformer(cfg, DataSpec.from_episodes(data, args.dataset)).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = sampler.sample()

    def step() -> int:
        for _ in range(10):
            loss = model(batch).loss
            opt.zero_grad()
            loss.backward()
            opt.step()
        return 10

    step()
    step_rate, _ = median_rate(step, 3)
    share = step_rate / rate
    result = {"machine": machine(), "dataset": args.dataset, "transitions": len(flat), "episodes": len(data),
              "load_seconds": load_s, "batches_per_s": rate, "ms_per_batch": 1000 / rate,
              "train_steps_per_s": step_rate, "sampling_share_of_step": share, "peak_rss_mb": peak_rss_mb()}
    print(f"{args.dataset}: {len(flat):,} transitions, loaded in {load_s:.1f} s")
    print(f"sampler: {rate:,.0f} batches/s ({1000 / rate:.2f} ms per batch of {args.batch_size} x {cfg.context_len})")
    print(f"a DT training step: {1000 / step_rate:.0f} ms -> sampling is {100 * share:.1f}% of a step")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
