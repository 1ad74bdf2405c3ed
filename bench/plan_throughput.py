"""Planning speed of the Trajectory Transformer: ms per planned env step, with and without the KV cache.

Plans for real Hopper-v5 observations with a paper-size TT (4 layers, 4 heads, embed 128, 100 bins;
random weights and bins fitted on the shared data unless --model gives a trained one), one env, the
real context of the previous steps, at beam 32 / horizon 5 and at the paper's beam 128 / horizon 15.
Both paths compute the same plan (tests/test_tt.py); the uncached one reruns the whole window per token.

    python bench/plan_throughput.py [--quick] [--model DIR] [--threads 1] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import RESULTS, dataset_path, machine, peak_rss_mb, write_json  # noqa: E402

from seqrl.data.importers import load_d4rl_hdf5  # noqa: E402
from seqrl.data.windows import FlatEpisodes  # noqa: E402
from seqrl.hub import from_pretrained  # noqa: E402
from seqrl.models.tt import TrajectoryTransformer, TTConfig  # noqa: E402
from seqrl.planning import TTPolicy  # noqa: E402
from seqrl.training import make_spec  # noqa: E402


def ms_per_step(model: TrajectoryTransformer, beam: int, horizon: int, steps: int, use_cache: bool) -> float:
    """Median ms per planned env step over `steps` steps of one Hopper episode (after `plan_context` warm steps,
    so the context is full as in the steady state)."""
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=0)
    policy = TTPolicy(model, 1, beam_width=beam, horizon=horizon, use_cache=use_cache)
    policy.reset(np.zeros(1), np.arange(1), np.arange(1))
    reward, times = np.zeros(1), []
    warm = model.cfg.plan_context
    for i in range(warm + steps):
        t0 = time.perf_counter()
        action = policy.act(obs[None].astype(np.float32), reward, np.arange(1))
        if i >= warm:
            times.append(time.perf_counter() - t0)
        obs, r, term, trunc, _ = env.step(action[0])
        reward = np.array([r])
        if term or trunc:
            obs, _ = env.reset(seed=i + 1)
            policy.reset(np.zeros(1), np.arange(1), np.arange(1))
            reward = np.zeros(1)
    return 1000 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="a trained seqrl TT on Hopper-v5 (default: random weights)")
    ap.add_argument("--steps", type=int, default=5, help="planned env steps timed per cached setting")
    ap.add_argument("--uncached-steps", type=int, default=1, help="the same for the uncached path (slow)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="beam 32 / horizon 5 only, 2 steps")
    ap.add_argument("--json", default=str(RESULTS / "plan_throughput.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.model:
        model = from_pretrained(args.model)
    else:
        data = load_d4rl_hdf5(dataset_path("hopper-medium-replay-v5"))
        torch.manual_seed(0)
        cfg = TTConfig(context_len=5)
        model = TrajectoryTransformer(cfg, make_spec(data, "hopper-medium-replay-v5"))
        model.fit_tokenizer(FlatEpisodes(data, discount=cfg.discount, termination_penalty=cfg.termination_penalty))
    model.eval()
    settings = [(32, 5)] if args.quick else [(32, 5), (128, 15)]
    steps = 2 if args.quick else args.steps
    rows = []
    print(f"{'beam':>5} {'horizon':>7} {'cached ms/step':>15} {'uncached ms/step':>17} {'speedup':>8}")
    for beam, horizon in settings:
        cached = ms_per_step(model, beam, horizon, steps, True)
        uncached = ms_per_step(model, beam, horizon, min(steps, args.uncached_steps), False)
        rows.append({"beam_width": beam, "horizon": horizon, "cached_ms_per_step": cached,
                     "uncached_ms_per_step": uncached, "speedup": uncached / cached})
        print(f"{beam:>5} {horizon:>7} {cached:>15.0f} {uncached:>17.0f} {uncached / cached:>7.1f}x", flush=True)
    write_json(args.json, {"machine": machine(), "model": args.model or "random weights (paper size, context 5)",
                           "n_expand": model.cfg.n_expand, "plan_context": model.cfg.plan_context,
                           "threads": args.threads, "settings": rows, "peak_rss_mb": peak_rss_mb()})


if __name__ == "__main__":
    main()
