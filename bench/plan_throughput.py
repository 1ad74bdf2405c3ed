"""Planning speed of the Trajectory Transformer: ms per planned env step, with and without the KV cache.

Plans for real Hopper-v5 observations with paper-size TTs (4 layers, 4 heads, embed 128, 100 bins;
random weights and bins fitted on the shared data unless --model / --banded-model give trained ones),
one env, the real context of the previous steps, at beam 32 / horizon 5 and at the paper's beam 128 /
horizon 15. Two forms: the paper's TT (full attention over the window: the cache is recomputed where
the window moves) and a TT trained with --attention-band 1 (streamed through a sliding cache). Both
paths plan the same states with the same random state; the uncached one reruns the forward over the
whole window for every token. Their logits agree to float rounding (printed); a beam search of
thousands of draws can still break a near-tie the other way, so "same actions" is reported.

    python bench/plan_throughput.py [--quick] [--model DIR] [--banded-model DIR] [--threads 1] [--json FILE]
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

from seqrl.data.episodes import Episodes  # noqa: E402
from seqrl.data.importers import load_d4rl_hdf5  # noqa: E402
from seqrl.data.spec import DataSpec  # noqa: E402
from seqrl.data.windows import FlatEpisodes  # noqa: E402
from seqrl.hub import from_pretrained  # noqa: E402
from seqrl.models.tt import TrajectoryTransformer, TTConfig  # noqa: E402
from seqrl.policies.tt import TTPolicy, token_window  # noqa: E402


def time_plans(model: TrajectoryTransformer, beam: int, horizon: int, context: int,
               steps: int) -> tuple[float, float, bool, float]:
    """Median ms per planned env step, cached and uncached, at the same states of one Hopper episode.

    The cached policy drives the episode; after `context` steps (a full context, the steady state)
    each of the next `steps` states is also planned by an uncached policy given the same context and
    random state. Returns (cached ms, uncached ms, whether both chose the same actions, the share of the cached
    path's time in forwards over a whole window: at the first token of a plan and, for the paper's form,
    wherever the window moves)."""
    import copy

    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=0)
    window_s = [0.0]  # cached path: time in forwards over a whole window (more than the one new token)
    forward = model.cached_logits

    def timed_forward(tokens, *args):
        t0 = time.perf_counter()
        out = forward(tokens, *args)
        if tokens.shape[1] > 1:
            window_s[0] += time.perf_counter() - t0
        return out

    model.cached_logits = timed_forward
    try:
        opts = {"beam_width": beam, "horizon": horizon, "plan_context": context}
        cached = TTPolicy(model, 1, use_cache=True, **opts)
        cached.reset(np.zeros(1), np.arange(1), np.arange(1))
        reward, times, same = np.zeros(1), {True: [], False: []}, True
        for i in range(context + steps):
            timed = i >= context
            if timed:
                uncached = TTPolicy(model, 1, use_cache=False, **opts)
                for name in ("context", "prev_obs", "prev_action", "t", "rngs"):
                    setattr(uncached, name, copy.deepcopy(getattr(cached, name)))
                t0 = time.perf_counter()
                slow = uncached.act(obs[None].astype(np.float32), reward, np.arange(1))
                times[False].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            action = cached.act(obs[None].astype(np.float32), reward, np.arange(1))
            if timed:
                times[True].append(time.perf_counter() - t0)
                same &= bool(np.array_equal(action, slow))
            obs, r, term, trunc, _ = env.step(action[0])
            reward = np.array([r])
            if term or trunc:
                raise SystemExit("bench: the episode ended during warm-up; use another --model or fewer --steps")
            if i == context - 1:  # the timed steps start: count their cached forwards only
                window_s[0] = 0.0
    finally:
        del model.cached_logits  # the class's method again
    share = window_s[0] / sum(times[True])  # a ratio of totals over the timed steps (the table's ms are medians)
    return 1000 * float(np.median(times[True])), 1000 * float(np.median(times[False])), same, share


def logit_gap(model: TrajectoryTransformer, rows: int = 64, transitions: int = 3) -> float:
    """Largest |logit difference| between the cached and uncached paths over `transitions` transitions of
    tokens after a full 5-transition context (the window slides at every transition)."""
    d, n = model.transition_dim, model.cfg.num_bins
    g = torch.Generator().manual_seed(0)
    prefix = torch.randint(0, n, (rows, model.cfg.plan_window * d + model.spec.obs_dim), generator=g)
    first = torch.zeros(rows, dtype=torch.long)
    fast, slow = (token_window(model, prefix, first, model.cfg.plan_window, c) for c in (True, False))
    gap = 0.0
    with torch.no_grad():
        for _ in range(transitions * d):
            a, b = fast.next_logits(), slow.next_logits()
            gap = max(gap, float((a - b).abs().max()))
            token = torch.randint(0, n, (rows,), generator=g)
            fast.append(token)
            slow.append(token)
    return gap


def random_model(data: Episodes, band: int) -> TrajectoryTransformer:
    """A paper-size TT on Hopper-v5 (5-transition windows) with random weights and bins fitted on `data`."""
    torch.manual_seed(0)
    cfg = TTConfig(context_len=5, attention_band=band)
    model = TrajectoryTransformer(cfg, DataSpec.from_episodes(data, "hopper-medium-replay-v5"))
    model.prepare(FlatEpisodes(data, discount=cfg.discount, termination_penalty=cfg.termination_penalty))
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="a trained seqrl TT on Hopper-v5 (default: random weights)")
    ap.add_argument("--banded-model", default=None,
                    help="a trained seqrl TT with --attention-band on Hopper-v5 (default: random weights, band 1)")
    ap.add_argument("--steps", type=int, default=2, help="env steps planned both ways per setting")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="beam 32 / horizon 5 only, 1 step")
    ap.add_argument("--json", default=str(RESULTS / "plan_throughput.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = None if args.model and args.banded_model else load_d4rl_hdf5(dataset_path("hopper-medium-replay-v5"))
    models = {"window": from_pretrained(args.model) if args.model else random_model(data, 0),
              "banded": from_pretrained(args.banded_model) if args.banded_model else random_model(data, 1)}
    if models["window"].band is not None or models["banded"].band is None:
        raise SystemExit("plan_throughput.py: --model takes a TT without --attention-band, --banded-model one with it")
    steps = 1 if args.quick else args.steps
    rows, gaps = [], {}
    print(f"{'form':>6} {'beam':>5} {'horizon':>7} {'context':>7} {'cached ms/step':>15} {'uncached ms/step':>17} "
          f"{'speedup':>8} same plan whole-window forwards")
    for form, model in models.items():
        model.eval()
        paper = model.cfg.plan_context
        # (beam, horizon, context transitions): the paper's two beam settings, and the one bench/quality.py
        # evaluates with (1 context transition + 4 imagined fit the 5-transition window: it never slides)
        settings = [(32, 5, paper)] if args.quick else [(32, 5, paper), (128, 15, paper), (32, 4, 1)]
        for beam, horizon, context in settings:
            cached, uncached, same, share = time_plans(model, beam, horizon, context, steps)
            rows.append({"form": form, "beam_width": beam, "horizon": horizon, "plan_context": context,
                         "cached_ms_per_step": cached, "uncached_ms_per_step": uncached, "speedup": uncached / cached,
                         "same_actions": same, "cached_window_recompute_share": share})
            print(f"{form:>6} {beam:>5} {horizon:>7} {context:>7} {cached:>15.0f} {uncached:>17.0f} "
                  f"{uncached / cached:>7.1f}x {str(same):>9} {100 * share:>13.0f}%", flush=True)
        gaps[form] = logit_gap(model)
        print(f"{form}: largest |logit difference| cached vs uncached over 3 sliding-window transitions: "
              f"{gaps[form]:.1e}")
    write_json(args.json, {"machine": machine(), "max_logit_difference": gaps,
                           "models": {"window": args.model or "random weights (paper size, context 5)",
                                      "banded": args.banded_model or "random weights (paper size, context 5, band 1)"},
                           "n_expand": models["window"].cfg.n_expand, "plan_window": models["window"].cfg.plan_window,
                           "transition_dim": models["window"].transition_dim, "threads": args.threads,
                           "settings": rows, "peak_rss_mb": peak_rss_mb()})


if __name__ == "__main__":
    main()
