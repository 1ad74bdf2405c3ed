"""Evaluation throughput: seqrl's batched evaluator vs the HF-blog / official-DT rollout loop on Hopper-v5.

The peer loop runs one env, re-feeds the last K steps to transformers.DecisionTransformerModel at every
step under torch.no_grad (no cache). seqrl steps --num-envs envs together with one batched forward per
step, two ways, both exact: (1) a paper DT, recomputing its K-step window (its weights, from --model, are
also copied into the peer); (2) a DT trained with --attention-band (--banded-model), streamed through a
sliding key/value cache that computes each token once. Same architecture and size throughout (random
weights where no model is given); the stream's actions are checked against recomputing its training
window at every step. With --baseline DIR (a checkout of earlier code), the streamed evaluation runs under
both codes in turn, each in its own process, --repeats times, and the medians of its env.step share and
rate are reported side by side.

    python bench/eval_throughput.py [--quick] [--num-envs 16] [--threads 1] [--baseline DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import (  # noqa: E402
    dt_forward_flops,
    dt_stream_flops,
    gemm_gflops,
    machine,
    peak_rss_mb,
    write_json,
)

from seqrl.data.spec import DataSpec  # noqa: E402
from seqrl.evaluation.rollout import rollout  # noqa: E402
from seqrl.hub import from_pretrained, save_pretrained  # noqa: E402
from seqrl.models.dt import DecisionTransformer, DTConfig
from seqrl.models.transformers_dt import to_transformers  # noqa: E402
from seqrl.policies.dt import DTStreamPolicy, dt_policy  # noqa: E402


def hf_blog_loop(model, env_id: str, episodes: int, target: float, mean, std, scale: float, k: int, seed: int):
    """The HF blog's evaluation: batch 1, whole K-step window every step, no cache.

    Episode i is reset with seed + i. Returns (env steps/s, share of time in env.step, steps, returns).
    """
    env = gym.make(env_id)
    returns = []
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    steps, env_time, t0 = 0, 0.0, time.perf_counter()
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        states = torch.from_numpy(obs).reshape(1, obs_dim).float()
        actions = torch.zeros((0, act_dim))
        rewards = torch.zeros(0)
        target_return = torch.tensor(target / scale).reshape(1, 1)
        timesteps = torch.tensor(0).reshape(1, 1)
        done = False
        t = 0
        returns.append(0.0)
        while not done:
            actions = torch.cat([actions, torch.zeros((1, act_dim))], dim=0)
            rewards = torch.cat([rewards, torch.zeros(1)])
            with torch.no_grad():
                s = ((states - mean) / std)[-k:].reshape(1, -1, obs_dim)
                a = actions[-k:].reshape(1, -1, act_dim)
                r = target_return[:, -k:].reshape(1, -1, 1)
                ts = timesteps[:, -k:]
                pad = k - s.shape[1]
                mask = torch.cat([torch.zeros(pad), torch.ones(s.shape[1])]).long().reshape(1, -1)
                s = torch.cat([torch.zeros((1, pad, obs_dim)), s], dim=1)
                a = torch.cat([torch.zeros((1, pad, act_dim)), a], dim=1)
                r = torch.cat([torch.zeros((1, pad, 1)), r], dim=1)
                ts = torch.cat([torch.zeros((1, pad), dtype=torch.long), ts], dim=1)
                out = model(states=s, actions=a, rewards=None, returns_to_go=r, timesteps=ts, attention_mask=mask,
                            return_dict=True)
                action = out.action_preds[0, -1]
            actions[-1] = action
            t_env = time.perf_counter()
            obs, reward, term, trunc, _ = env.step(action.numpy())
            env_time += time.perf_counter() - t_env
            done = term or trunc
            states = torch.cat([states, torch.from_numpy(obs).reshape(1, obs_dim).float()], dim=0)
            rewards[-1] = reward
            returns[-1] += float(reward)
            target_return = torch.cat([target_return, (target_return[0, -1] - reward / scale).reshape(1, 1)], dim=1)
            t += 1
            timesteps = torch.cat([timesteps, torch.ones((1, 1), dtype=torch.long) * t], dim=1)
            steps += 1
    total = time.perf_counter() - t0
    return steps / total, env_time / total, steps, returns


def policy_history(model: DecisionTransformer, env_id: str, num_envs: int, steps: int) -> tuple[torch.Tensor, ...]:
    """Roll num_envs envs `steps` steps with dt_policy, commanded 3600 (envs that fall keep stepping: the
    histories stay valid inputs).  -> observations [E, T, obs_dim], targets [E, T], actions [E, T, act_dim]"""
    envs = [gym.make(env_id) for _ in range(num_envs)]
    policy = dt_policy(model, num_envs)
    obs = np.stack([e.reset(seed=i)[0] for i, e in enumerate(envs)])
    policy.reset(np.full(num_envs, 3600.0), np.arange(num_envs))
    reward, slots = np.zeros(num_envs), np.arange(num_envs)
    o, r, a = [], [], []
    for _ in range(steps):
        action = policy.act(obs, reward, slots)
        o.append(torch.as_tensor(obs, dtype=torch.float32))
        # R_t, as the policy fed it (it drops at the next act)
        r.append(torch.from_numpy(policy.targets.target).float())
        a.append(torch.as_tensor(action, dtype=torch.float32))
        out = [e.step(x) for e, x in zip(envs, action)]
        obs, reward = np.stack([x[0] for x in out]), np.array([x[1] for x in out])
    return torch.stack(o, 1), torch.stack(r, 1), torch.stack(a, 1)


def step_windows(o: torch.Tensor, r: torch.Tensor, a: torch.Tensor, k: int) -> list[tuple[torch.Tensor, ...]]:
    """For each step t, the k-step window model.act() takes there: left-padded at the episode start, the
    action slot of step t still empty. o [E, T, obs_dim], r [E, T], a [E, T, act_dim] from policy_history."""
    e, steps = r.shape
    pad = lambda x: torch.cat([torch.zeros(e, k - 1, *x.shape[2:], dtype=x.dtype), x], 1)  # noqa: E731
    o, r, a = pad(o), pad(r), pad(a)
    ts, mask = pad(torch.arange(steps).expand(e, steps)), pad(torch.ones(e, steps, dtype=torch.int64))
    windows = []
    for t in range(steps):  # the window ending at step t: padded rows t .. t+k-1
        w = slice(t, t + k)
        actions = a[:, w].clone()
        actions[:, -1] = 0
        windows.append((o[:, w], actions, r[:, w], ts[:, w], mask[:, w]))
    return windows


def fast_path_candidates(model: DecisionTransformer, env_id: str, num_envs: int, steps: int) -> dict:
    """How far two shortcuts move the actions off the exact K-step recompute, on the same histories.

    Rolls num_envs envs `steps` steps with the exact policy, then recomputes every action (a) under bf16
    autocast from the same windows and (b) as a sliding key/value cache computes it: one pass over the
    whole history in which each token sees its last 3K-1 tokens, so deeper layers' keys/values of old
    tokens carry tokens the exact window has dropped. Max |action difference| from step K on, raw units.
    """
    k = model.cfg.context_len
    o, r, exact = policy_history(model, env_id, num_envs, steps)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = torch.stack([model.act(*w).float() for w in step_windows(o, r, exact, k)], 1)
    with torch.no_grad():
        h = model.hidden_states(o, exact, r, torch.arange(steps).expand(num_envs, steps),
                                torch.ones(num_envs, steps, dtype=torch.int64), band=3 * k - 1)
        sliding = model.env_action(h)
    return {name: {"max_action_diff": float((x - exact)[:, k:].abs().max()),
                   "median_action_diff": float((x - exact)[:, k:].abs().amax(-1).median())}
            for name, x in (("bf16_recompute", bf16), ("sliding_kv_cache", sliding))}


def stream_exactness(model: DecisionTransformer, env_id: str, num_envs: int, steps: int) -> dict:
    """Max |streamed action - model.act on the context_len-step training window ending at that step|,
    over num_envs envs x `steps` steps of the streaming policy. Raw action units."""
    o, r, streamed = policy_history(model, env_id, num_envs, steps)
    ref = torch.stack([model.act(*w) for w in step_windows(o, r, streamed, model.cfg.context_len)], 1)
    return {"max_action_diff": float((ref - streamed).abs().max()), "envs": num_envs, "steps": steps}


class CountedPolicy:
    """A policy that counts its act() calls: over a rollout, env steps / calls = envs stepped per call."""

    def __init__(self, policy: DTStreamPolicy):
        self.policy, self.calls = policy, 0

    def reset(self, targets: np.ndarray, slots: np.ndarray, episodes: Optional[np.ndarray] = None) -> None:
        self.policy.reset(targets, slots, episodes)

    def act(self, obs: np.ndarray, last_reward: np.ndarray, slots: np.ndarray,
            goal: Optional[np.ndarray] = None) -> np.ndarray:
        self.calls += 1
        return self.policy.act(obs, last_reward, slots, goal)


def policy_call_profile(model: DecisionTransformer, num_envs: int, calls: int = 200) -> dict:
    """What one DT policy act() for num_envs envs costs, all slots stepping: wall microseconds (as the rollout
    times the policy) and the number of PyTorch calls it makes (torch functions and tensor methods,
    indexing included, as a TorchFunctionMode sees them), i.e. how much of a call is per-operator overhead
    rather than arithmetic."""
    from torch.overrides import TorchFunctionMode

    class Count(TorchFunctionMode):
        calls = 0

        def __torch_function__(self, func, types, args=(), kwargs=None):
            Count.calls += 1
            return func(*args, **(kwargs or {}))

    policy = dt_policy(model, num_envs)
    policy.reset(np.full(num_envs, 3600.0), np.arange(num_envs))
    g = np.random.default_rng(0)
    obs, reward, slots = g.normal(size=(num_envs, model.spec.obs_dim)), np.ones(num_envs), np.arange(num_envs)
    for _ in range(model.cfg.context_len):  # a full history
        policy.act(obs, reward, slots)
    t0 = time.perf_counter()
    for _ in range(calls):
        policy.act(obs, reward, slots)
    us = 1e6 * (time.perf_counter() - t0) / calls
    with Count():
        policy.act(obs, reward, slots)
    return {"num_envs": num_envs, "us_per_call": us, "torch_calls_per_call": Count.calls,
            "us_per_torch_call": us / Count.calls}


STREAMED_EVAL = """
import json, sys, torch
from seqrl.evaluation.rollout import rollout
from seqrl.hub import from_pretrained
from seqrl.policies.dt import dt_policy
model, episodes, num_envs, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
torch.set_num_threads(threads)
res = rollout(dt_policy(from_pretrained(model), num_envs), "Hopper-v5", episodes, target=3600.0, num_envs=num_envs,
              seed=0)
print(json.dumps({"env_step_share": res.env_step_seconds / res.total_seconds,
                  "env_steps_per_s": sum(res.lengths) / res.total_seconds}))
"""


def streamed_vs_baseline(model_dir: str, baseline: str, episodes: int, num_envs: int, threads: int,
                         repeats: int) -> dict:
    """The streamed evaluation of one saved banded model under this code and under `baseline`, alternating,
    each run in a fresh process with that checkout first on the path. -> medians and every run."""
    roots = {"seqrl": str(Path(__file__).resolve().parents[1]), "baseline": str(Path(baseline).resolve())}
    runs: dict[str, list[dict]] = {name: [] for name in roots}
    for _ in range(repeats):
        for name, root in roots.items():
            env = {**os.environ, "PYTHONPATH": root}
            out = subprocess.run([sys.executable, "-c", STREAMED_EVAL, model_dir, str(episodes), str(num_envs),
                                  str(threads)], cwd=root, env=env, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    medians = {name: {k: float(np.median([r[k] for r in rs])) for k in rs[0]} for name, rs in runs.items()}
    commit = subprocess.run(["git", "-C", baseline, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    return {"baseline_commit": commit or baseline, "repeats": repeats, "episodes": episodes, **medians, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="a trained seqrl DT on Hopper-v5 (default: random weights)")
    ap.add_argument("--banded-model", default=None,
                    help="a trained seqrl DT with --attention-band on Hopper-v5 (default: random weights, band 20)")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="a few episodes, under a minute")
    ap.add_argument("--baseline", default=None, help="a checkout of earlier code: its streamed evaluation beside")
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs per code with --baseline")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit(f"eval_throughput.py: --repeats must be at least 1; got {args.repeats}")
    if args.baseline and not (Path(args.baseline) / "seqrl").is_dir():
        raise SystemExit(f"eval_throughput.py: --baseline {args.baseline} is not a seqrl checkout (no seqrl/ in it)")
    torch.set_num_threads(args.threads)
    episodes = 8 if args.quick else args.episodes
    env_id = "Hopper-v5"
    if args.model:
        model = from_pretrained(args.model)
    else:
        torch.manual_seed(0)
        spec = DataSpec(obs_shape=[11], act_dim=3, discrete=False, action_low=[-1.0] * 3, action_high=[1.0] * 3,
                        state_mean=[0.0] * 11, state_std=[1.0] * 11, max_ep_len=1000, env_id=env_id)
        model = DecisionTransformer(DTConfig(), spec).eval()
    spec = model.spec
    if args.banded_model:
        banded = from_pretrained(args.banded_model)
    else:
        torch.manual_seed(0)
        banded = DecisionTransformer(DTConfig(attention_band=20, context_len=60), spec).eval()
    hf = to_transformers(model)
    mean, std = (torch.tensor(x, dtype=torch.float32) for x in (spec.state_mean, spec.state_std))
    target = 3600.0

    hf_rate, hf_env_share, hf_steps, _ = hf_blog_loop(hf, env_id, max(2, episodes // 4), target, mean, std,
                                                   model.cfg.return_scale, model.cfg.context_len, seed=0)
    n = min(args.num_envs, episodes)  # the envs a rollout of `episodes` runs
    res = rollout(dt_policy(model, n), env_id, episodes, target=target, num_envs=n, seed=0)
    counted = CountedPolicy(dt_policy(banded, n))
    stream = rollout(counted, env_id, episodes, target=target, num_envs=n, seed=0)
    stream_rate = sum(stream.lengths) / stream.total_seconds
    rate = sum(res.lengths) / res.total_seconds
    model_s = res.total_seconds - res.env_step_seconds  # the policy (model and buffers) and the loop
    flops = dt_forward_flops(model.cfg.embed_dim, model.cfg.n_layer, model.cfg.context_len, 1)  # one act()
    gemm = gemm_gflops()
    env_s_per_step = res.env_step_seconds / sum(res.lengths)
    # if every act() ran at the GEMM rate and nothing else cost time: the exact path's ceiling
    ceiling = 1 / (env_s_per_step + flops / (gemm * 1e9))
    result = {
        "machine": machine(), "command": " ".join(["python", "bench/eval_throughput.py", *sys.argv[1:]]),
        "env_id": env_id, "model": args.model or "random weights", "num_envs": n,
        "hf_loop": {"env_steps_per_s": hf_rate, "env_step_share": hf_env_share, "env_steps": hf_steps},
        "seqrl": {"env_steps_per_s": rate, "env_step_share": res.env_step_seconds / res.total_seconds,
                  "env_steps": int(sum(res.lengths)), "mean_return": float(np.mean(res.returns)),
                  "model_mflop_per_env_step": flops / 1e6, "policy_us_per_env_step": 1e6 * model_s / sum(res.lengths),
                  "model_gflops": flops * sum(res.lengths) / model_s / 1e9},
        "seqrl_streamed": {"model": args.banded_model or "random weights", "attention_band":
                           banded.cfg.attention_band, "context_len": banded.cfg.context_len,
                           "env_steps_per_s": stream_rate,
                           "env_step_share": stream.env_step_seconds / stream.total_seconds,
                           "env_steps": int(sum(stream.lengths)), "mean_return": float(np.mean(stream.returns)),
                           "speedup_vs_hf_loop": stream_rate / hf_rate,
                           "policy_us_per_env_step": 1e6 * (stream.total_seconds - stream.env_step_seconds)
                           / sum(stream.lengths),
                           "model_mflop_per_env_step": dt_stream_flops(banded.cfg.embed_dim, banded.cfg.n_layer,
                                                                       banded.new_stream(1).cache.size) / 1e6,
                           "env_us_per_env_step": 1e6 * stream.env_step_seconds / sum(stream.lengths),
                           "exactness": stream_exactness(banded, env_id, 4 if args.quick else 8,
                                                         100 if args.quick else 300),
                           "call_profile": policy_call_profile(banded, n),
                           "call_profile_1_env": policy_call_profile(banded, 1),
                           "mean_envs_per_call": sum(stream.lengths) / counted.calls},
        "gemm_256_gflops": gemm, "exact_ceiling_env_steps_per_s": ceiling,
        "exact_ceiling_speedup": ceiling / hf_rate,
        "recompute_speedup_vs_hf_loop": rate / hf_rate,
        # the faster exact evaluator; the stream needs a model trained with a band (another model than the peer's)
        "speedup_vs_hf_loop": max(rate, stream_rate) / hf_rate,
        "speedup_vs_hf_loop_path": "stream (banded model)" if stream_rate > rate else "recompute",
        "fast_path_candidates": fast_path_candidates(model, env_id, 4 if args.quick else 8, 100 if args.quick else 300),
        "peak_rss_mb": peak_rss_mb(),
    }
    print(f"{'loop':<36} {'env steps/s':>12} {'time in env.step':>17}")
    print(f"{'HF blog (1 env, no cache)':<36} {hf_rate:>12.0f} {100 * hf_env_share:>16.0f}%")
    print(f"{f'seqrl ({n} envs, batched)':<36} {rate:>12.0f} "
          f"{100 * result['seqrl']['env_step_share']:>16.0f}%")
    st = result["seqrl_streamed"]
    print(f"{f'seqrl ({n} envs, banded, KV stream)':<36} {stream_rate:>12.0f} "
          f"{100 * st['env_step_share']:>16.0f}%")
    print(f"per env step: policy and loop {st['policy_us_per_env_step']:.0f} us, "
          f"env.step {st['env_us_per_env_step']:.0f} us, "
          f"{st['model_mflop_per_env_step']:.1f} MFLOP (stream); policy and loop "
          f"{result['seqrl']['policy_us_per_env_step']:.0f} us (recompute)")
    cp, one = st["call_profile"], st["call_profile_1_env"]
    print(f"one streamed act() for {cp['num_envs']} envs: {cp['us_per_call']:.0f} us, {cp['torch_calls_per_call']} "
          f"PyTorch calls ({cp['us_per_torch_call']:.1f} us each; for 1 env: {one['us_per_call']:.0f} us); its "
          f"{st['model_mflop_per_env_step'] * cp['num_envs']:.0f} MFLOP at the GEMM rate: "
          f"{st['model_mflop_per_env_step'] * cp['num_envs'] / gemm * 1e3:.0f} us")
    steady = cp["us_per_call"] / cp["num_envs"]
    print(f"the rollout's calls step {st['mean_envs_per_call']:.1f} envs on average "
          "(the last episodes run with fewer); "
          f"with all {cp['num_envs']} stepping, {steady:.0f} us of policy per env step against "
          f"{st['env_us_per_env_step']:.0f} us in env.step: "
          f"{100 * st['env_us_per_env_step'] / (st['env_us_per_env_step'] + steady):.0f}% in env.step")
    print(f"speedup: recompute {result['recompute_speedup_vs_hf_loop']:.1f}x, stream {st['speedup_vs_hf_loop']:.1f}x"
          f"   peak RSS {result['peak_rss_mb']:.0f} MB")
    print(f"stream vs recomputing its {st['context_len']}-step training window: actions differ by up to "
          f"{st['exactness']['max_action_diff']:.1e} "
          f"({st['exactness']['envs']} envs x {st['exactness']['steps']} steps)")
    print(f"exact recompute: {flops / 1e6:.0f} MFLOP per env step at {result['seqrl']['model_gflops']:.0f} GFLOP/s "
          f"(256x256 GEMM: {gemm:.0f}); at GEMM rate with nothing else: {ceiling:.0f} env steps/s = "
          f"{result['exact_ceiling_speedup']:.1f}x")
    for name, d in result["fast_path_candidates"].items():
        print(f"{name}: actions off the exact recompute by up to {d['max_action_diff']:.1e} "
              f"(median per step {d['median_action_diff']:.1e}); the bar is 1e-3")
    if args.baseline:
        with tempfile.TemporaryDirectory() as tmp:
            model_dir = args.banded_model
            if model_dir is None:  # the random banded model, saved for the other processes
                model_dir = str(Path(tmp) / "banded")
                save_pretrained(banded, model_dir)
            vs = result["streamed_vs_baseline"] = streamed_vs_baseline(model_dir, args.baseline, episodes, n,
                                                                       args.threads, args.repeats)
        print(f"stream, this code vs {vs['baseline_commit']} (median of {vs['repeats']} alternating runs): "
              f"{100 * vs['seqrl']['env_step_share']:.0f}% vs {100 * vs['baseline']['env_step_share']:.0f}% "
              f"in env.step, {vs['seqrl']['env_steps_per_s']:.0f} vs {vs['baseline']['env_steps_per_s']:.0f} "
              "env steps/s")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
