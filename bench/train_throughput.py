"""Training throughput: seqrl's DT step vs transformers.DecisionTransformerModel, same config, data, threads.

Both take the same windows (seqrl's sampler) and do forward, masked-MSE action loss, backward, clip 0.25
and an AdamW step; runs alternate so drift on the machine hits both alike.

    python bench/train_throughput.py [--steps 30] [--repeats 5] [--threads 1] [--compile] [--json FILE]

--schedule-estimate also times `seqrl train` itself (DT defaults, batch 64 per optimizer step) for
--estimate-steps steps in the ways a user scales it over this machine's cores: one process on one thread, one
process on two threads, and two data-parallel processes of one thread each (torchrun over gloo, batch 32 per
process), in fp32 and bf16; and reports the wall time 100,000 steps (the DT paper's schedule) would take.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import (  # noqa: E402
    dataset_path,
    dt_forward_flops,
    gemm_gflops,
    hf_decision_transformer,
    machine,
    median_rate,
    optimizer_steps,
    peak_rss_mb,
    write_json,
)

from seqrl.data.importers import load_source  # noqa: E402
from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes, WindowSampler  # noqa: E402
from seqrl.models.dt import DecisionTransformer, DTConfig  # noqa: E402
from seqrl.training.optim import param_groups  # noqa: E402


def flops_per_step(cfg: DTConfig, batch: int, pruned: bool = False) -> float:
    """Matmul FLOPs of forward + backward (3x forward) for one DT step; pruned: what seqrl executes (the last
    block at the K state tokens the loss reads), else the model's full work, as HF computes it."""
    return 3 * batch * dt_forward_flops(cfg.embed_dim, cfg.n_layer, cfg.context_len,
                                        cfg.context_len if pruned else None)


PAPER_STEPS = 100_000
LAYOUTS = {  # name -> (processes, threads per process)
    "1 process x 1 thread": (1, 1),
    "1 process x 2 threads": (1, 2),
    "2 processes x 1 thread": (2, 1),
}


def train_rate(dataset: Path, processes: int, threads: int, precision: str, steps: int, work: Path) -> float:
    """steps/s of `seqrl train` (median of its logged rates after the first log line)."""
    out = work / f"p{processes}-t{threads}-{precision}"
    args = ["-m", "seqrl", "train", "--dataset", str(dataset), "--out", str(out), "--steps", str(steps),
            "--batch-size", str(64 // processes), "--threads", str(threads), "--mixed-precision", precision,
            "--log-every", str(max(1, steps // 8)), "--checkpoint-every", str(steps), "--warmup-steps", "1000"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
    if processes > 1:
        env["ACCELERATE_USE_CPU"] = "1"
        args = ["-m", "torch.distributed.run", "--nproc_per_node", str(processes), "--master_port", "29531", *args]
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                       cwd=Path(__file__).resolve().parents[1])
    if r.returncode != 0:
        raise SystemExit(f"seqrl train ({processes} x {threads}, {precision}) failed: {r.stderr[-500:]}")
    rates = [json.loads(line)["steps_per_s"] for line in (out / "metrics.jsonl").read_text().splitlines()
             if "steps_per_s" in line]
    return statistics.median(rates[1:] or rates)


def schedule_estimate(dataset: Path, steps: int) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for precision in ("no", "bf16"):
            for name, (processes, threads) in LAYOUTS.items():
                rate = train_rate(dataset, processes, threads, precision, steps, Path(tmp))
                rows.append({"layout": name, "processes": processes, "threads": threads,
                             "precision": "fp32" if precision == "no" else precision, "steps_per_s": rate,
                             "hours_for_100k": PAPER_STEPS / rate / 3600})
                print(f"seqrl train, {name}, {rows[-1]['precision']}: {rate:.2f} steps/s -> "
                      f"{rows[-1]['hours_for_100k']:.1f} h for {PAPER_STEPS:,} steps", flush=True)
    return {"steps": steps, "rows": rows, "best": max(rows, key=lambda r: r["steps_per_s"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="hopper-medium-replay-v5")
    ap.add_argument("--steps", type=int, default=30, help="optimizer steps per timed run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--compile", action="store_true", help="also time seqrl's step under torch.compile (~80 s)")
    ap.add_argument("--schedule-estimate", action="store_true",
                    help="also time `seqrl train` over 1-2 processes and threads, and estimate 100k steps' wall time")
    ap.add_argument("--estimate-steps", type=int, default=300)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    data = load_source(str(dataset_path(args.dataset)))
    spec = DataSpec.from_episodes(data, args.dataset)
    cfg = DTConfig()
    sampler = WindowSampler(FlatEpisodes(data), cfg.context_len, args.batch_size, seed=0)
    batches = [sampler.sample() for _ in range(args.steps)]

    seqrl_model = DecisionTransformer(cfg, spec).train()
    hf = hf_decision_transformer(spec.obs_dim, spec.act_dim, spec.max_ep_len).train()
    mean, std = (torch.tensor(x, dtype=torch.float32) for x in (spec.state_mean, spec.state_std))

    def optimizer(m):
        return torch.optim.AdamW(param_groups(m, 1e-4), lr=1e-4)

    opts = {"seqrl": optimizer(seqrl_model), "hf": optimizer(hf)}

    compiled = torch.compile(seqrl_model) if args.compile else None

    def run_seqrl(autocast: bool = False, compile_: bool = False):
        return lambda: optimizer_steps(compiled if compile_ else seqrl_model, opts["seqrl"], batches, autocast,
                                       params=seqrl_model.parameters())

    def run_hf() -> int:
        opt = opts["hf"]
        for b in batches:  # the HF blog's model inputs: normalized states, scaled returns, masked MSE
            states = (b.observations - mean) / std
            out = hf(states=states, actions=b.actions, rewards=b.rewards[..., None],
                     returns_to_go=(b.returns_to_go / 1000.0)[..., None], timesteps=b.timesteps,
                     attention_mask=b.attention_mask, return_dict=True)
            m = b.attention_mask.bool()
            loss = torch.mean((out.action_preds[m] - b.actions[m]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(hf.parameters(), 0.25)
            opt.step()
        return len(batches)

    runs = {"seqrl_fp32": run_seqrl(False), "hf_fp32": run_hf, "seqrl_bf16": run_seqrl(True)}
    if args.compile:
        runs["seqrl_fp32_compiled"] = run_seqrl(False, compile_=True)
    for fn in runs.values():  # warm-up
        fn()
    rates: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(args.repeats):  # alternate
        for name, fn in runs.items():
            rates[name].append(median_rate(fn, 1)[0])
    import statistics

    med = {k: statistics.median(v) for k, v in rates.items()}
    gemm = gemm_gflops()
    work = flops_per_step(cfg, args.batch_size)
    done = {k: flops_per_step(cfg, args.batch_size, pruned=k.startswith("seqrl")) for k in runs}  # executed
    result = {
        "machine": machine(), "dataset": args.dataset, "batch_size": args.batch_size, "threads": args.threads,
        "steps_per_s": med, "all_rates": rates,
        "speedup_vs_hf_fp32": med["seqrl_fp32"] / med["hf_fp32"],
        "speedup_bf16_vs_hf_fp32": med["seqrl_bf16"] / med["hf_fp32"],
        "gflop_per_step": work / 1e9, "executed_gflop_per_step": {k: v / 1e9 for k, v in done.items()},
        "achieved_gflops": {k: v * done[k] / 1e9 for k, v in med.items()},
        "gemm_256_gflops": gemm, "peak_rss_mb": peak_rss_mb(),
    }
    if args.schedule_estimate:
        result["schedule_estimate"] = schedule_estimate(dataset_path(args.dataset), args.estimate_steps)
    print(f"{'run':<12} {'steps/s':>8} {'ms/step':>8} {'GFLOP/step':>10} {'GFLOP/s':>8}")
    for k, v in med.items():
        print(f"{k:<12} {v:>8.2f} {1000 / v:>8.1f} {done[k] / 1e9:>10.1f} {v * done[k] / 1e9:>8.1f}")
    print(f"seqrl fp32 / HF fp32: {result['speedup_vs_hf_fp32']:.2f}x   seqrl bf16 / HF fp32: "
          f"{result['speedup_bf16_vs_hf_fp32']:.2f}x   (256x256 fp32 GEMM: {gemm:.0f} GFLOP/s; "
          f"the model: {work / 1e9:.1f} GFLOP/step)   peak RSS {result['peak_rss_mb']:.0f} MB")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
