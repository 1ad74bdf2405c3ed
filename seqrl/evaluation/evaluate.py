"""evaluate(): a model x targets -> one result dict per target (the `seqrl eval --json` schema)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from seqrl.data.scores import normalized_score
from seqrl.data.spec import DataSpec
from seqrl.envs import env_max_steps, make_env, observation_space
from seqrl.errors import SeqrlError
from seqrl.evaluation.rollout import rollout
from seqrl.heads import make_policy


def env_mismatches(spec: DataSpec, env: Any) -> list[str]:
    """How the env's observation and action spaces differ from what the model was trained on (empty: none)."""
    import gymnasium as gym

    obs_space, act_space = observation_space(env), env.action_space
    found = []
    if spec.is_image:
        if tuple(obs_space.shape) != spec.input_shape:
            found.append(f"observations have shape {tuple(obs_space.shape)}, the model's {spec.input_shape}")
    else:
        obs_dim = int(obs_space.n) if isinstance(obs_space, gym.spaces.Discrete) else int(np.prod(obs_space.shape))
        if obs_dim != spec.obs_dim:
            found.append(f"observations have {obs_dim} values, the model's {spec.obs_dim}")
    discrete = isinstance(act_space, gym.spaces.Discrete)
    if discrete != spec.discrete:
        found.append(f"actions are {'discrete' if discrete else 'continuous'}, the model's "
                     f"{'discrete' if spec.discrete else 'continuous'}")
    elif discrete and int(act_space.n) != spec.num_actions:
        found.append(f"{act_space.n} actions, the model's {spec.num_actions}")
    elif not discrete:
        if int(np.prod(act_space.shape)) != spec.act_dim:
            found.append(f"actions have {int(np.prod(act_space.shape))} dimensions, the model's {spec.act_dim}")
        elif not (np.allclose(act_space.low, spec.action_low) and np.allclose(act_space.high, spec.action_high)):
            found.append(f"action bounds {np.asarray(act_space.low).tolist()}..{np.asarray(act_space.high).tolist()}"
                         f", the model's {spec.action_low}..{spec.action_high}")
    return found


def check_env(spec: DataSpec, env_id: str, env_kwargs: Optional[dict[str, Any]],
              max_episode_steps: Optional[int]) -> Optional[int]:
    """A one-line error before the first step when `env_id` is not an env the model can act in.
    -> the env's step limit (None: none)."""
    env = make_env(env_id, env_kwargs, max_episode_steps)
    try:
        found = env_mismatches(spec, env)
        limit = env_max_steps(env)
    finally:
        env.close()
    if found:
        trained = f" (trained on {spec.env_id})" if spec.env_id else ""
        raise SeqrlError(f"{env_id} does not fit this model{trained}: " + "; ".join(found))
    return limit


def evaluate(model: torch.nn.Module, env_id: str, targets: list[float], episodes: int = 10, num_envs: int = 10,
             seed: int = 0, env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
             video_dir: Optional[str] = None, policy_options: Optional[dict[str, Any]] = None,
             progress: bool = False) -> list[dict[str, Any]]:
    """Roll out `episodes` episodes per target; targets are raw returns, decremented by each reward.
    progress: report episodes done on stderr."""
    spec = model.spec
    limit = check_env(spec, env_id, env_kwargs, max_episode_steps)
    results = []
    for target in targets:
        policy = make_policy(model, max(1, min(num_envs, episodes)), **(policy_options or {}))
        res = rollout(policy, env_id, episodes, target=target, num_envs=num_envs, seed=seed, env_kwargs=env_kwargs,
                      max_episode_steps=max_episode_steps, render=video_dir is not None,
                      progress=f"eval target {target:g}" if progress else None)
        mean = float(np.mean(res.returns))
        results.append({
            "target_return": float(target), "returns": [float(r) for r in res.returns], "lengths": res.lengths,
            "mean_return": mean, "std_return": float(np.std(res.returns)),
            "normalized_score": normalized_score(mean, spec.ref_min_return, spec.ref_max_return),
            "episodes": episodes, "env_id": env_id, "seed": seed, "max_episode_steps": limit,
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
