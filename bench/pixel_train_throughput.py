"""Pixel DT training throughput: the DT step on 84x84 frames stacked 4 (Nature CNN encoder), fp32 and bf16.

The data are synthetic uint8 frames (the step's cost does not depend on their content) stored once per step
and stacked by index, as `seqrl collect` stores Atari and CarRacing data. Reports steps/s, the matmul and
convolution GFLOP/s against a 256x256 fp32 GEMM timed in the same run, the bytes each stored transition
takes against storing whole stacks, and the peak RSS. Runs alternate fp32 / bf16.

    python bench/pixel_train_throughput.py [--batch-size 32] [--context-len 10] [--steps 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import (  # noqa: E402
    dt_forward_flops,
    gemm_gflops,
    machine,
    median_rate,
    optimizer_steps,
    peak_rss_mb,
    write_json,
)

from seqrl.data.episodes import Episodes  # noqa: E402
from seqrl.data.spec import DataSpec  # noqa: E402
from seqrl.data.windows import FlatEpisodes, WindowSampler  # noqa: E402
from seqrl.models.dt import DecisionTransformer, DTConfig  # noqa: E402
from seqrl.models.encoders import NATURE_CNN_LAYERS  # noqa: E402
from seqrl.training.optim import param_groups  # noqa: E402

FRAME, STACK, ACTIONS = 84, 4, 4  # Atari preprocessing: 84x84 grayscale, 4 frames, Breakout's 4 actions


def cnn_flops_per_image(size: int, channels: int, out_dim: int) -> float:
    """Forward multiply-add FLOPs of the Nature CNN on one [channels, size, size] input."""
    total, side = 0.0, size
    for out_channels, kernel, stride in NATURE_CNN_LAYERS:
        side = (side - kernel) // stride + 1
        total += 2 * side * side * out_channels * kernel * kernel * channels
        channels = out_channels
    return total + 2 * side * side * channels * out_dim


def synthetic_frames(episodes: int, length: int, seed: int = 0) -> Episodes:
    rng = np.random.default_rng(seed)
    eps = [{"observations": rng.integers(0, 256, (length, FRAME, FRAME), dtype=np.uint8),
            "actions": rng.integers(0, ACTIONS, length), "rewards": rng.random(length).astype(np.float32),
            "terminations": np.arange(length) == length - 1, "truncations": np.zeros(length, bool)}
           for _ in range(episodes)]
    space = {"type": "Box", "shape": [STACK, FRAME, FRAME], "low": [0.0], "high": [255.0]}
    return Episodes(eps, {"frame_stack": STACK, "observation_space": space,
                          "action_space": {"type": "Discrete", "n": ACTIONS}})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--context-len", type=int, default=10, help="the DT paper's Atari context is 30")
    ap.add_argument("--steps", type=int, default=5, help="optimizer steps per timed run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = synthetic_frames(episodes=20, length=500)
    spec = DataSpec.from_episodes(data, "synthetic-pixels")
    cfg = DTConfig(context_len=args.context_len)
    sampler = WindowSampler(FlatEpisodes(data), cfg.context_len, args.batch_size, seed=0)
    batches = [sampler.sample() for _ in range(args.steps)]
    model = DecisionTransformer(cfg, spec).train()
    opt = torch.optim.AdamW(param_groups(model, 1e-4), lr=1e-4)

    runs = {name: (lambda autocast=autocast: optimizer_steps(model, opt, batches, autocast))
            for name, autocast in (("fp32", False), ("bf16", True))}
    for fn in runs.values():  # warm-up
        fn()
    rates: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(args.repeats):
        for name, fn in runs.items():
            rates[name].append(median_rate(fn, 1)[0])
    med = {k: statistics.median(v) for k, v in rates.items()}
    gemm = gemm_gflops()
    frames = args.batch_size * cfg.context_len
    cnn = 3 * frames * cnn_flops_per_image(FRAME, STACK, cfg.embed_dim)  # forward + backward
    transformer = 3 * args.batch_size * dt_forward_flops(cfg.embed_dim, cfg.n_layer, cfg.context_len, cfg.context_len)
    work = cnn + transformer
    result = {"machine": machine(), "batch_size": args.batch_size, "context_len": cfg.context_len,
              "threads": args.threads, "frame": [STACK, FRAME, FRAME], "steps_per_s": med, "all_rates": rates,
              "gflop_per_step": work / 1e9, "cnn_share_of_flops": cnn / work,
              "achieved_gflops": {k: v * work / 1e9 for k, v in med.items()}, "gemm_256_gflops": gemm,
              "bytes_per_transition": FRAME * FRAME, "bytes_per_transition_stacks_stored": STACK * FRAME * FRAME,
              "peak_rss_mb": peak_rss_mb()}
    print(f"pixel DT, batch {args.batch_size} x context {cfg.context_len} = {frames} stacks of {STACK}x{FRAME}x{FRAME} "
          f"per step, {work / 1e9:.1f} GFLOP/step ({100 * cnn / work:.0f}% in the CNN)")
    for k, v in med.items():
        print(f"  {k}: {v:.2f} steps/s, {1000 / v:.0f} ms/step, {v * work / 1e9:.1f} GFLOP/s "
              f"({100 * v * work / 1e9 / gemm:.0f}% of the {gemm:.0f} GFLOP/s GEMM)")
    print(f"  {FRAME * FRAME} bytes per stored transition (whole stacks: {STACK * FRAME * FRAME}); "
          f"peak RSS {result['peak_rss_mb']:.0f} MB")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
