"""Shared bits of the bench scripts: the dataset, the HF peer model, timing, machine description, JSON."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
RESULTS = ROOT / "bench" / "results"


def dataset_path(name: str) -> Path:
    path = SHARED / f"{name}.hdf5"
    if not path.is_file():
        raise SystemExit(f"bench: {path} not found (the shared datasets sit beside the repo in ../shared)")
    return path


def machine(load: bool = True) -> dict[str, Any]:
    """Where a bench ran: date, CPU, cores, torch, threads and, with `load`, the 15-minute load average when it
    wrote its results (runnable processes, the bench's own included: above 1 per core, runs shared the cores)."""
    where = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "cpu": platform.processor() or platform.machine(),
             "cores": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads()}
    return {**where, "load_15min": round(os.getloadavg()[2], 1)} if load else where


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def median_rate(fn: Callable[[], int], repeats: int) -> tuple[float, list[float]]:
    """Run fn (returns units of work) `repeats` times; median units/s and all rates."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates), rates


def optimizer_steps(model: torch.nn.Module, opt: torch.optim.Optimizer, batches: list, autocast: bool,
                    params: Any = None, clip: float = 0.25) -> int:
    """One training step per batch (forward under bf16 autocast or not, backward, clip, AdamW step) -> steps."""
    params = list(params if params is not None else model.parameters())  # a generator would clip only once
    for b in batches:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss = model(b).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
    return len(batches)


def gemm_gflops(n: int = 256, iters: int = 200) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(10):
        a @ b
    t0 = time.perf_counter()
    for _ in range(iters):
        a @ b
    return 2 * n**3 * iters / (time.perf_counter() - t0) / 1e9


def block_flops(embed_dim: int, new: int, queries: int, keys: int) -> float:
    """Matmul FLOPs of one GPT-2 block: keys/values for `new` tokens; query, attention over `keys` keys,
    projection and 4x MLP for `queries` tokens."""
    h = embed_dim
    return 2 * new * 2 * h * h + 2 * queries * 10 * h * h + 2 * 2 * queries * keys * h


def dt_forward_flops(embed_dim: int, n_layer: int, context_len: int, last_queries: int | None = None) -> float:
    """Matmul FLOPs of one DT forward over a 3K-token window (per window).

    last_queries: how many tokens the last block computes queries, attention output and MLP for (seqrl
    computes only the tokens it reads: K state tokens in training, 1 when acting); keys and values are
    computed for all 3K tokens. None: every token in every block, as GPT2Model computes it.
    """
    n = 3 * context_len
    q = n if last_queries is None else last_queries
    return (n_layer - 1) * block_flops(embed_dim, n, n, n) + block_flops(embed_dim, n, q, n)


def dt_stream_flops(embed_dim: int, n_layer: int, cache_slots: int) -> float:
    """Matmul FLOPs of one streamed DT step (per env): 3 new tokens attend over the whole ring of
    cache_slots keys (masked slots included), the last block computes only s_t."""
    return (n_layer - 1) * block_flops(embed_dim, 3, 3, cache_slots) + block_flops(embed_dim, 3, 1, cache_slots)


def hf_decision_transformer(obs_dim: int, act_dim: int, max_ep_len: int = 1000, embed: int = 128, n_layer: int = 3,
                            n_head: int = 1, dropout: float = 0.1):
    """transformers.DecisionTransformerModel at the DT paper's gym settings (as the HF blog configures it)."""
    from transformers import DecisionTransformerConfig, DecisionTransformerModel
    from transformers.utils import logging

    logging.set_verbosity_error()
    cfg = DecisionTransformerConfig(state_dim=obs_dim, act_dim=act_dim, hidden_size=embed, max_ep_len=max_ep_len,
                                    n_layer=n_layer, n_head=n_head, n_inner=4 * embed, activation_function="relu",
                                    resid_pdrop=dropout, embd_pdrop=dropout, attn_pdrop=dropout, n_positions=1024,
                                    action_tanh=True)
    return DecisionTransformerModel(cfg)


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    if not path:
        return
    write_atomic(Path(path), json.dumps(payload, indent=2))
    print(f"wrote {path}")


def write_atomic(path: Path, text: str) -> None:
    """Write a file whole or not at all: a stop mid-write leaves the previous version."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def merge_rows(path: str | Path, rows: list[dict[str, Any]]) -> None:
    """Merge result rows into a JSON file of rows, one per (dataset, head, seed, steps); newer rows win."""
    path = Path(path)
    old = json.loads(path.read_text())["rows"] if path.is_file() else []
    key = lambda r: (r["dataset"], r["head"], r["seed"], r["steps"])  # noqa: E731
    merged = {key(r): r for r in old}
    merged.update({key(r): r for r in rows})
    # rows from runs at other times: the load average of the moment of merging says nothing about them
    write_atomic(path, json.dumps({"machine": machine(load=False), "rows": sorted(merged.values(), key=key)},
                                  indent=2))


def train_minutes(cell: list[dict[str, Any]]) -> str:
    """Mean wall minutes of a cell's trainings, with their CPU minutes where recorded (runs sharing the
    cores take longer by the wall clock, not by the CPU)."""
    wall = f"{statistics.mean([r['train_seconds'] for r in cell]) / 60:.1f}"
    cpu = [r["train_cpu_seconds"] for r in cell if "train_cpu_seconds" in r]
    return wall if not cpu else wall + f" ({statistics.mean(cpu) / 60:.1f} CPU" + (
        f", {len(cpu)} of {len(cell)} seeds)" if len(cpu) < len(cell) else ")")
