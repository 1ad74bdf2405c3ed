"""The one registry: head name -> (config class, model class, policy class)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from seqrl.errors import SeqrlError
from seqrl.models.dt import DecisionTransformer, DTConfig, DTPolicy


@dataclass(frozen=True)
class Head:
    config_cls: type
    model_cls: type
    policy_cls: type
    tags: tuple[str, ...]


HEADS: dict[str, Head] = {
    "dt": Head(DTConfig, DecisionTransformer, DTPolicy, ("decision-transformer",)),
}


def get_head(name: str) -> Head:
    if name not in HEADS:
        raise SeqrlError(f"unknown --algo {name!r}; choose from {', '.join(HEADS)}")
    return HEADS[name]


def make_policy(model: Any, num_envs: int) -> Any:
    """The rollout policy for a loaded model."""
    for head in HEADS.values():
        if isinstance(model, head.model_cls):
            return head.policy_cls(model, num_envs)
    raise SeqrlError(f"no policy for model type {type(model).__name__}")
