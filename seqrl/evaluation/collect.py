"""`seqrl collect`: a recorded rollout of a behaviour policy (random, scripted expert, saved model), saved
as a seqrl dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from seqrl.data.episodes import Episodes
from seqrl.data.importers import complete_metadata
from seqrl.envs import env_max_steps, is_goal_env, make_env, observation_space, space_to_json
from seqrl.errors import SeqrlError
from seqrl.evaluation.rollout import rollout
from seqrl.heads import make_policy
from seqrl.hub import from_pretrained
from seqrl.policies.base import Policy
from seqrl.policies.behaviour import make_behaviour_policy

MODEL_PREFIX = "model:"


def collection_policy(spec: str, env_id: str, env: Any, seed: int, num_envs: int, target: Optional[float],
                      expert_gain: float) -> tuple[Policy, float]:
    """--policy as (policy, target to command): model:DIR rolls a saved model out at `target` (default: the
    best return in its data); behaviour policies take no target."""
    if spec.startswith(MODEL_PREFIX) and len(spec) > len(MODEL_PREFIX):
        model = from_pretrained(spec[len(MODEL_PREFIX):])
        return make_policy(model, num_envs), target if target is not None else model.spec.return_max
    return make_behaviour_policy(spec, env_id, env, seed, expert_gain), 0.0


def collect(env_id: str, policy_spec: str, episodes: int, out: Optional[str] = None, seed: int = 0, num_envs: int = 8,
            env_kwargs: Optional[dict[str, Any]] = None, target: Optional[float] = None,
            max_episode_steps: Optional[int] = None, expert_gain: float = 1.0,
            progress: bool = False) -> tuple[Path, Episodes]:
    """Roll out a behaviour policy and save the episodes as a seqrl dataset."""
    if episodes <= 0:
        raise SeqrlError(f"--episodes must be > 0; got {episodes}")
    default = f"{env_id.replace('/', '_')}-{policy_spec.replace(':', '-').replace('/', '_')}"
    out_path = Path(out) if out else Path("data") / default
    if out_path.exists():
        raise SeqrlError(f"{out_path} already exists; choose another --out or remove it")
    env = make_env(env_id, env_kwargs, max_episode_steps)
    policy, cmd_target = collection_policy(policy_spec, env_id, env, seed, num_envs, target, expert_gain)
    res = rollout(policy, env_id, episodes, target=cmd_target, num_envs=num_envs, seed=seed, env_kwargs=env_kwargs,
                  max_episode_steps=max_episode_steps, record=True, progress="collect" if progress else None)
    md = complete_metadata({"env_id": env_id, "env_kwargs": dict(env_kwargs or {}),
                            "observation_space": space_to_json(observation_space(env)),
                            "action_space": space_to_json(env.action_space),
                            "max_episode_steps": max_episode_steps or env_max_steps(env),
                            "source": f"seqrl collect --policy {policy_spec} --seed {seed}"
                            + (f" --expert-gain {expert_gain:g}" if expert_gain != 1.0 else ""),
                            "format": "seqrl"}, None)
    if is_goal_env(env):
        md["goal_space"] = space_to_json(env.observation_space["desired_goal"])
    env.close()
    data = Episodes(res.episodes or [], md)
    data.save(out_path)
    return out_path, data
