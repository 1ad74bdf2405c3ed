"""Trajectory Transformer training throughput at the paper's config, on Hopper and HalfCheetah dimensions.

One optimizer step (forward, weighted cross-entropy, backward, clip 1.0, AdamW) of the paper's model (4
layers, 4 heads, embed 128, 100 bins, 10-transition sequences, attention dropout 0.1) at the paper's batch
of 256 windows, taken as one batch or as 4 accumulated micro-batches of 64 (`--batch-size 64 --grad-accum 4`),
on synthetic transitions of each env's shape, fp32 and bf16 autocast. With --baseline DIR (a checkout of an
earlier commit), the same configurations run on that code too, alternating with this checkout's. Each run is a
fresh process (its own peak RSS); the 256x256 GEMM rate is measured by each run beside its steps, and the
table reports GFLOP/s against it.

    python bench/tt_train_throughput.py [--steps 2] [--repeats 1] [--baseline DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, gemm_gflops, machine, peak_rss_mb, write_json  # noqa: E402

DIMS = {"hopper": (11, 3), "halfcheetah": (17, 6)}
PAPER_BATCH = 256
LAYOUTS = {"256": (256, 1), "64x4": (64, 4)}  # name -> (windows per micro-batch, micro-batches per step)


def tt_flops_per_step(obs_dim: int, act_dim: int, batch: int, context_len: int = 10, embed: int = 128,
                      layers: int = 4, bins: int = 100) -> float:
    """Matmul FLOPs of forward + backward (3x forward) for one TT step: every block on every token (the
    attention as a full L x L product, as it is computed), and the per-column output layer. Work that is
    recomputed (the MLP's first product, with recompute_mlp) is not counted."""
    n = context_len * (obs_dim + act_dim + 2) - 1  # input tokens of a sequence
    per_block = 2 * n * 12 * embed * embed + 2 * 2 * n * n * embed
    return 3 * batch * (layers * per_block + 2 * n * embed * bins)


OP_KINDS = {  # profile categories: aten ops by what they do
    "GEMM (mm, addmm, bmm)": ("aten::mm", "aten::addmm", "aten::bmm"),
    "dropout random bits": ("aten::random_", "aten::lt", "aten::ge"),
    "copies and dtype casts": ("aten::copy_",),
    "elementwise mul / add / fill": ("aten::mul", "aten::mul_", "aten::add", "aten::add_", "aten::masked_fill",
                                     "aten::masked_fill_", "aten::zero_", "aten::fill_"),
    "GELU and its backward": ("aten::gelu", "aten::gelu_backward"),
    "softmax and its backward": ("aten::_softmax", "aten::_softmax_backward_data"),
    "LayerNorm and its backward": ("aten::native_layer_norm", "aten::native_layer_norm_backward"),
}


def profile_shares(step) -> dict[str, float]:
    """Share of one step's self CPU time per OP_KINDS category (the rest: "other")."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    shares: dict[str, float] = {}
    for e in events:
        kind = next((k for k, ops in OP_KINDS.items() if e.key in ops), "other")
        shares[kind] = shares.get(kind, 0.0) + e.self_cpu_time_total / total
    return dict(sorted(shares.items(), key=lambda kv: -kv[1]))


def one_run(env: str, bf16: bool, layout: str, steps: int, profiled: bool = False) -> dict:
    """In this process: build the model, time `steps` optimizer steps after one warm-up step."""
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
    micro, accum = LAYOUTS[layout]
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
    cfg = TTConfig()
    flat = FlatEpisodes(data, discount=cfg.discount, termination_penalty=cfg.termination_penalty)
    model = TrajectoryTransformer(cfg, DataSpec.from_episodes(data, env))
    model.prepare(flat)
    model.train()
    opt = torch.optim.AdamW(param_groups(model, 0.1), lr=6e-4, betas=(0.9, 0.95))
    sampler = WindowSampler(flat, cfg.context_len, micro, seed=0, anchor="end")

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        for _ in range(accum):
            b = sampler.sample()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = model(b).loss / accum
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
    flops = tt_flops_per_step(obs_dim, act_dim, PAPER_BATCH)
    row = {"env": env, "bf16": bf16, "layout": layout, "batch_size": micro, "grad_accum": accum,
           "seconds_per_step": seconds, "gflop_per_step": flops / 1e9, "gflops": flops / seconds / 1e9,
           "gemm_256_gflops": gemm, "share_of_gemm": flops / seconds / 1e9 / gemm, "peak_rss_mb": peak_rss_mb()}
    if profiled:
        row["profile"] = profile_shares(step)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--envs", nargs="+", default=list(DIMS), choices=list(DIMS))
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--baseline", default=None, help="a checkout of earlier code, run in fp32 at batch 256 beside")
    ap.add_argument("--profile", action="store_true",
                    help="profile one more step of this checkout's fp32 runs: time per kind of op")
    ap.add_argument("--one", nargs=4, metavar=("ROOT", "ENV", "BF16", "LAYOUT"), help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.one:  # a child process: one configuration of the code at ROOT, JSON on stdout
        root, env, bf16, layout = args.one
        sys.path.insert(0, root)
        print(json.dumps(one_run(env, bf16 == "1", layout, args.steps, args.profile and bf16 == "0")))
        return
    codes = {"seqrl": str(ROOT)}
    if args.baseline:
        codes["baseline"] = str(Path(args.baseline).resolve())
    configs = [(code, env, bf16, layout) for env in args.envs for layout in args.layouts
               for bf16 in [p == "bf16" for p in args.precisions] for code in codes
               if code == "seqrl" or (not bf16 and layout == "256")]
    rows = []
    for _ in range(args.repeats):
        for code, env, bf16, layout in configs:
            profiled = ["--profile"] if args.profile and code == "seqrl" else []
            r = subprocess.run([sys.executable, __file__, "--one", codes[code], env, str(int(bf16)), layout,
                                "--steps", str(args.steps), *profiled], capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"run {code} {env} {layout} bf16={bf16} failed: {r.stderr.strip().splitlines()[-1]}")
            row = {"code": code, **json.loads(r.stdout.strip().splitlines()[-1])}
            rows.append(row)
            print(f"{code:<8} {env:<12} {layout:<5} {'bf16' if bf16 else 'fp32'}: {row['seconds_per_step']:6.2f} "
                  f"s/step, {row['gflops']:5.1f} GFLOP/s = {100 * row['share_of_gemm']:3.0f}% of the GEMM "
                  f"({row['gemm_256_gflops']:.0f}), peak RSS {row['peak_rss_mb']:.0f} MB", flush=True)
    speedups = {}
    if args.baseline:
        for env in args.envs:
            def median(code: str, layout: str) -> float:
                return statistics.median(r["seconds_per_step"] for r in rows if r["code"] == code and
                                         r["env"] == env and r["layout"] == layout and not r["bf16"])
            speedups[env] = {layout: median("baseline", "256") / median("seqrl", layout) for layout in args.layouts}
    write_json(args.json, {"machine": machine(), "rows": rows, "steps": args.steps, "speedup_vs_baseline": speedups,
                           "baseline": args.baseline and subprocess.run(
                               ["git", "-C", args.baseline, "rev-parse", "--short", "HEAD"], capture_output=True,
                               text=True).stdout.strip(),
                           "command": " ".join(["python", "bench/tt_train_throughput.py", *sys.argv[1:]])})


if __name__ == "__main__":
    main()
