"""The one registry: head name -> config class, model class, policy class, fixed settings, training defaults.

Adding a head = one model module + one entry here; it then runs through the same trainer, evaluator,
checkpoints, Hub card and tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from seqrl.errors import SeqrlError
from seqrl.models.dt import DecisionTransformer, DTConfig, DTPolicy
from seqrl.models.rvs import RvSConfig, RvSModel, RvSPolicy


@dataclass(frozen=True)
class Head:
    config_cls: type
    model_cls: type
    policy_cls: type
    tags: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)  # config fields this head fixes (not CLI options)
    train_defaults: dict[str, Any] = field(default_factory=dict)  # TrainConfig defaults for this head


RVS_TRAIN = {"lr": 1e-3, "batch_size": 1024, "warmup_steps": 0, "weight_decay": 0.0, "grad_clip": 0.0}

HEADS: dict[str, Head] = {
    "dt": Head(DTConfig, DecisionTransformer, DTPolicy, ("decision-transformer",)),
    "rvs-r": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "reward-conditioned"), {"conditioning": "reward"},
                  RVS_TRAIN),
    "rvs-g": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "goal-conditioned"), {"conditioning": "goal"}, RVS_TRAIN),
    "bc": Head(RvSConfig, RvSModel, RvSPolicy, ("behavior-cloning",), {"conditioning": "none"}, RVS_TRAIN),
}


def get_head(name: str) -> Head:
    if name not in HEADS:
        raise SeqrlError(f"unknown --algo {name!r}; choose from {', '.join(HEADS)}")
    return HEADS[name]


def algo_of(model: Any) -> str:
    """The registry name of a model instance."""
    for name, head in HEADS.items():
        if isinstance(model, head.model_cls) and all(getattr(model.cfg, k) == v for k, v in head.settings.items()):
            return name
    raise SeqrlError(f"not a seqrl model: {type(model).__name__}")


def model_config(name: str, **values: Any) -> Any:
    """The head's config with its fixed settings applied."""
    head = get_head(name)
    names = {f.name for f in dataclasses.fields(head.config_cls)}
    return head.config_cls(**{k: v for k, v in values.items() if k in names and k not in head.settings}, **head.settings)


def make_policy(model: Any, num_envs: int, **options: Any) -> Any:
    """The rollout policy for a loaded model; options (hold_target, goal) go to heads that take them."""
    head = get_head(algo_of(model))
    given = {k: v for k, v in options.items() if v not in (None, False)}
    if head.policy_cls is DTPolicy and given:
        raise SeqrlError(f"{', '.join('--' + k.replace('_', '-') for k in given)} does not apply to a dt model")
    if head.policy_cls is DTPolicy:
        return DTPolicy(model, num_envs)
    return head.policy_cls(model, num_envs, **options)
