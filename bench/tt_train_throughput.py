"""Trajectory Transformer training throughput at the paper's config, on Hopper and HalfCheetah dimensions.

One optimizer step (forward, weighted cross-entropy, backward, clip 1.0, AdamW) of the paper's model (4
layers, 4 heads, embed 128, 100 bins, 10-transition sequences) and batch (256), on synthetic transitions of
each env's shape, with the paper's attention dropout 0.1 and with 0 (where CPU attention runs its fused
kernel), fp32 and bf16 autocast. Each run is a fresh process (its own peak RSS); runs alternate; the
256x256 GEMM rate is measured by each run beside it, and the table reports GFLOP/s against it.

    python bench/tt_train_throughput.py [--steps 2] [--repeats 1] [--batch-size 256] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import gemm_gflops, machine, peak_rss_mb, write_json  # noqa: E402

DIMS = {"hopper": (11, 3), "halfcheetah": (17, 6)}


def tt_flops_per_step(obs_dim: int, act_dim: int, batch: int, context_len: int = 10, embed: int = 128,
                      layers: int = 4, bins: int = 100) -> float:
    """Matmul FLOPs of forward + backward (3x forward) for one TT step: every block on every token (the
    attention as a full L x L product, as it is computed), and the per-column output layer."""
    n = context_len * (obs_dim + act_dim + 2) - 1  # input tokens of a sequence
    per_block = 2 * n * 12 * embed * embed + 2 * 2 * n * n * embed
    return 3 * batch * (layers * per_block + 2 * n * embed * bins)


def one_run(env: str, attn_dropout: float, bf16: bool, batch: int, steps: int) -> dict:
    """In this process: build the model, time `steps` steps after one warm-up step."""
    import numpy as np
    import torch

    from seqrl.data.episodes import Episodes
    from seqrl.data.spec import DataSpec
    from seqrl.data.windows import FlatEpisodes, WindowSampler
    from seqrl.models.tt import TrajectoryTransformer
    from seqrl.models.tt_config import TTConfig
    from seqrl.training.optim import param_groups

    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, act_dim = DIMS[env]
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(20):  # 20k transitions, as the HalfCheetah dataset
        n = 1000
        trunc = np.zeros(n, bool)
        trunc[-1] = True
        episodes.append({"observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
                         "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                         "rewards": rng.normal(size=n).astype(np.float32), "terminations": np.zeros(n, bool),
                         "truncations": trunc})
    box = {"type": "Box", "shape": [act_dim], "low": [-1.0] * act_dim, "high": [1.0] * act_dim}
    data = Episodes(episodes, {"action_space": box})
    cfg = TTConfig(attn_dropout=attn_dropout)
    flat = FlatEpisodes(data, discount=cfg.discount, termination_penalty=cfg.termination_penalty)
    model = TrajectoryTransformer(cfg, DataSpec.from_episodes(data, env))
    model.prepare(flat)
    model.train()
    opt = torch.optim.AdamW(param_groups(model, 0.1), lr=6e-4, betas=(0.9, 0.95))
    sampler = WindowSampler(flat, cfg.context_len, batch, seed=0, anchor="end")

    def step() -> None:
        b = sampler.sample()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model(b).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    step()
    gemm_before = gemm_gflops()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    seconds = (time.perf_counter() - t0) / steps
    gemm = (gemm_before + gemm_gflops()) / 2
    flops = tt_flops_per_step(obs_dim, act_dim, batch)
    return {"env": env, "attn_dropout": attn_dropout, "bf16": bf16, "batch_size": batch, "seconds_per_step": seconds,
            "gflop_per_step": flops / 1e9, "gflops": flops / seconds / 1e9, "gemm_256_gflops": gemm,
            "share_of_gemm": flops / seconds / 1e9 / gemm, "peak_rss_mb": peak_rss_mb()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--envs", nargs="+", default=list(DIMS))
    ap.add_argument("--one", nargs=3, metavar=("ENV", "ATTN_DROPOUT", "BF16"), help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.one:  # a child process: one configuration, JSON on stdout
        env, p, bf16 = args.one
        print(json.dumps(one_run(env, float(p), bf16 == "1", args.batch_size, args.steps)))
        return
    configs = [(env, p, bf16) for env in args.envs for p in (0.1, 0.0) for bf16 in (0, 1)]
    rows = []
    for _ in range(args.repeats):
        for env, p, bf16 in configs:
            r = subprocess.run([sys.executable, __file__, "--one", env, str(p), str(bf16), "--steps", str(args.steps),
                                "--batch-size", str(args.batch_size)], capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"run {env} {p} {bf16} failed: {r.stderr.strip().splitlines()[-1]}")
            row = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"{env:<12} attn dropout {p:<4} {'bf16' if bf16 else 'fp32'}: {row['seconds_per_step']:6.2f} s/step, "
                  f"{row['gflops']:5.1f} GFLOP/s = {100 * row['share_of_gemm']:3.0f}% of the GEMM "
                  f"({row['gemm_256_gflops']:.0f}), peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
    write_json(args.json, {"machine": machine(), "rows": rows, "steps": args.steps,
                           "command": " ".join(["python", "bench/tt_train_throughput.py", *sys.argv[1:]])})


if __name__ == "__main__":
    main()
