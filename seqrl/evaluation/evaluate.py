"""evaluate(): a model x targets -> one result dict per target (the `seqrl eval --json` schema)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from seqrl.data.scores import normalized_score
from seqrl.evaluation.rollout import rollout
from seqrl.heads import make_policy


def evaluate(model: torch.nn.Module, env_id: str, targets: list[float], episodes: int = 10, num_envs: int = 10,
             seed: int = 0, env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
             video_dir: Optional[str] = None, policy_options: Optional[dict[str, Any]] = None) -> list[dict[str, Any]]:
    """Roll out `episodes` episodes per target; targets are raw returns, decremented by each reward."""
    spec = model.spec
    results = []
    for target in targets:
        policy = make_policy(model, max(1, min(num_envs, episodes)), **(policy_options or {}))
        res = rollout(policy, env_id, episodes, target=target, num_envs=num_envs, seed=seed, env_kwargs=env_kwargs,
                      max_episode_steps=max_episode_steps, render=video_dir is not None)
        mean = float(np.mean(res.returns))
        results.append({
            "target_return": float(target), "returns": [float(r) for r in res.returns], "lengths": res.lengths,
            "mean_return": mean, "std_return": float(np.std(res.returns)),
            "normalized_score": normalized_score(mean, spec.ref_min_return, spec.ref_max_return),
            "episodes": episodes, "env_id": env_id, "seed": seed,
            "env_steps_per_s": float(sum(res.lengths) / res.total_seconds),
            "success_rate": None if res.successes is None else float(np.mean(res.successes)),
        })
        if video_dir is not None:
            write_video(res.frames, Path(video_dir) / f"target-{target:g}.mp4")
    return results


def write_video(frames: list, path: Path, fps: int = 30) -> None:
    """MP4 of RGB frames via imageio; says why and goes on when frames or an encoder are missing."""
    frames = [f for f in frames if f is not None]
    if not frames:
        print(f"no frames to record for {path.name}: the env has no working renderer here "
              "(MuJoCo needs MUJOCO_GL=egl or osmesa); continuing without video")
        return
    try:
        import imageio.v2 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(str(path), frames, fps=fps)
        print(f"wrote {path}")
    except Exception as e:  # no ffmpeg plugin, unwritable dir, ...
        print(f"could not write {path}: {type(e).__name__}: {e}; continuing without video")


def format_table(results: list[dict[str, Any]]) -> str:
    """The table `seqrl eval` prints."""
    success = any(r.get("success_rate") is not None for r in results)
    rows = [("target", "mean return", "std", "normalized", *(("success",) if success else ()), "episodes",
             "env steps/s")]
    for r in results:
        ns = "-" if r["normalized_score"] is None else f"{r['normalized_score']:.1f}"
        sr = (f"{100 * r['success_rate']:.0f}%",) if success else ()
        rows.append((f"{r['target_return']:g}", f"{r['mean_return']:.1f}", f"{r['std_return']:.1f}", ns, *sr,
                     str(r["episodes"]), f"{r['env_steps_per_s']:.0f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows)
