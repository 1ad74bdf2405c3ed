"""The peer on the quality table: transformers.DecisionTransformerModel trained and evaluated HF-blog style.

Same data file, same paper settings as `seqrl train --algo dt` (embed 128, 3 layers, 1 head, K=20, dropout
0.1, batch 64, AdamW lr 1e-4 wd 1e-4, grad clip 0.25, warmup 1k then constant, return scale 1000), but the
HF blog's sampling (length-weighted episodes, a window that STARTS at a uniform index, left-padded, actions
padded with -10), its masked-MSE loss and its rollout loop (batch 1, no cache; episode i reset with seed i,
as `seqrl eval --seed 0` does). Writes rows with head "hf-dt" into bench/results/quality.json.

    python bench/hf_reference.py --seeds 0 1 2 --steps 10000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common import RESULTS, dataset_path, hf_decision_transformer, merge_rows  # noqa: E402
from eval_throughput import hf_blog_loop  # noqa: E402

from seqrl.data.importers import load_d4rl_hdf5  # noqa: E402
from seqrl.data.scores import normalized_score, reference_returns  # noqa: E402


class BlogCollator:
    """The HF blog's DecisionTransformerGymDataCollator, over numpy arrays, with its own RNG."""

    def __init__(self, episodes: list[dict], k: int, scale: float, rng: np.random.Generator):
        self.eps, self.k, self.scale, self.rng = episodes, k, scale, rng
        obs = np.concatenate([e["observations"] for e in episodes])
        self.mean, self.std = obs.mean(0), obs.std(0) + 1e-6
        lengths = np.array([len(e["rewards"]) for e in episodes])
        self.p = lengths / lengths.sum()
        self.rtg = [np.cumsum(e["rewards"][::-1])[::-1].astype(np.float32) for e in episodes]

    def sample(self, batch: int) -> dict[str, torch.Tensor]:
        k = self.k
        out: dict[str, list] = {n: [] for n in ("s", "a", "r", "rtg", "t", "m")}
        for i in self.rng.choice(len(self.eps), size=batch, p=self.p):
            e = self.eps[i]
            n = len(e["rewards"])
            si = int(self.rng.integers(0, n))
            s = e["observations"][si:si + k]
            tlen, pad = len(s), k - len(s)
            out["s"].append(np.concatenate([np.zeros((pad, s.shape[1])), (s - self.mean) / self.std]))
            a = e["actions"][si:si + k]
            out["a"].append(np.concatenate([np.full((pad, a.shape[1]), -10.0), a]))
            out["r"].append(np.concatenate([np.zeros(pad), e["rewards"][si:si + k]]))
            out["rtg"].append(np.concatenate([np.zeros(pad), self.rtg[i][si:si + k]]) / self.scale)
            ts = np.arange(si, si + tlen)
            out["t"].append(np.concatenate([np.zeros(pad, dtype=np.int64), np.minimum(ts, 999)]))
            out["m"].append(np.concatenate([np.zeros(pad), np.ones(tlen)]))
        f = lambda x: torch.tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
        return {"states": f(out["s"]), "actions": f(out["a"]), "rewards": f(out["r"])[..., None],
                "returns_to_go": f(out["rtg"])[..., None], "timesteps": torch.tensor(np.stack(out["t"])),
                "attention_mask": torch.tensor(np.stack(out["m"]), dtype=torch.long)}


def train_and_eval(dataset: str, seed: int, steps: int, warmup: int, episodes: int, target: float) -> dict:
    torch.manual_seed(seed)
    data = load_d4rl_hdf5(dataset_path(dataset))
    col = BlogCollator(data.episodes, 20, 1000.0, np.random.default_rng(seed))
    obs_dim, act_dim = data.episodes[0]["observations"].shape[1], data.episodes[0]["actions"].shape[1]
    model = hf_decision_transformer(obs_dim, act_dim).train()
    decay = [p for p in model.parameters() if p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 1e-4}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min((s + 1) / warmup, 1.0))
    t0 = time.perf_counter()
    for step in range(steps):
        b = col.sample(64)
        out = model(**b, return_dict=True)
        m = b["attention_mask"] > 0
        loss = torch.mean((out.action_preds[m] - b["actions"][m]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        opt.step()
        sched.step()
        if (step + 1) % 1000 == 0:
            print(f"seed {seed} step {step + 1} loss {loss.item():.4f} {time.perf_counter() - t0:.0f}s", flush=True)
    train_s = time.perf_counter() - t0
    model.eval()
    t0 = time.perf_counter()
    mean, std = torch.tensor(col.mean, dtype=torch.float32), torch.tensor(col.std, dtype=torch.float32)
    *_, returns = hf_blog_loop(model, data.metadata["env_id"], episodes, target, mean, std, col.scale, col.k, seed=0)
    score = normalized_score(float(np.mean(returns)), *reference_returns(data.metadata["env_id"]))
    return {"dataset": dataset, "head": "hf-dt", "seed": seed, "steps": steps, "target": target,
            "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "normalized_score": score, "episodes": episodes, "train_seconds": train_s,
            "eval_seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="hopper-medium-replay-v5")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--target", type=float, default=3600.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=str(RESULTS / "quality.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    command = " ".join(["python", "bench/hf_reference.py", *sys.argv[1:]])
    for seed in args.seeds:
        row = train_and_eval(args.dataset, seed, args.steps, args.warmup, args.episodes, args.target)
        row["command"] = command
        print(json.dumps(row), flush=True)
        merge_rows(args.json, [row])  # after every seed, so a killed run keeps the seeds it finished


if __name__ == "__main__":
    main()
