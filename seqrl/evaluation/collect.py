"""`seqrl collect`: a recorded rollout of a behaviour policy (random, scripted expert, saved model), saved
as a seqrl dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from seqrl.data.episodes import Episodes
from seqrl.data.importers import complete_metadata
from seqrl.envs import env_max_steps, is_goal_env, observation_space, space_to_json
from seqrl.errors import SeqrlError
from seqrl.evaluation.rollout import EnvSlots, rollout, rollout_envs
from seqrl.heads import make_policy
from seqrl.hub import from_pretrained
from seqrl.policies.base import Policy
from seqrl.policies.behaviour import make_behaviour_policy

MODEL_PREFIX = "model:"


def collection_policy(spec: str, env_id: str, envs: list[Any], seed: int, target: Optional[float],
                      expert_gain: float) -> tuple[Policy, float]:
    """--policy as (policy, target to command): model:DIR rolls a saved model out at `target` (default: the
    best return in its data); behaviour policies take no target."""
    if spec.startswith(MODEL_PREFIX) and len(spec) > len(MODEL_PREFIX):
        model = from_pretrained(spec[len(MODEL_PREFIX):])
        return make_policy(model, len(envs)), target if target is not None else model.spec.return_max
    return make_behaviour_policy(spec, env_id, envs, seed, expert_gain), 0.0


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
    slots = EnvSlots(env_id, rollout_envs(num_envs, episodes), episodes, seed, env_kwargs, max_episode_steps, False)
    env = slots.envs[0]
    policy, cmd_target = collection_policy(policy_spec, env_id, slots.envs, seed, target, expert_gain)
    res = rollout(policy, env_id, episodes, target=cmd_target, seed=seed, record=True,
                  progress="collect" if progress else None, envs=slots)
    md = complete_metadata({"env_id": env_id, "env_kwargs": dict(env_kwargs or {}),
                            "observation_space": space_to_json(observation_space(env)),
                            "action_space": space_to_json(env.action_space),
                            "max_episode_steps": max_episode_steps or env_max_steps(env),
                            **({"frame_stack": slots.frame_stack} if slots.frame_stack > 1 else {}),
                            "source": f"seqrl collect --policy {policy_spec} --seed {seed}"
                            + (f" --expert-gain {expert_gain:g}" if expert_gain != 1.0 else ""),
                            "format": "seqrl"}, None)
    if is_goal_env(env):
        md["goal_space"] = space_to_json(env.observation_space["desired_goal"])
    data = Episodes(res.episodes or [], md)
    data.save(out_path)
    return out_path, data
