"""The one registry: head name -> config class, model class, policy, fixed settings, training defaults.

Adding a head = one model module (config with `data_needs()` + a `HeadModel`), one policy module and one
entry here; it then runs through the same trainer, evaluator, checkpoints, Hub card and CLI.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from seqrl.errors import SeqrlError
from seqrl.models.base import HeadModel
from seqrl.models.dt import DecisionTransformer, DTConfig
from seqrl.models.rvs import RvSConfig, RvSModel
from seqrl.models.tt import PlannerConfig, TrajectoryTransformer, TTConfig
from seqrl.policies.base import Policy
from seqrl.policies.dt import dt_policy
from seqrl.policies.rvs import GoalOptions, RewardOptions, RvSPolicy
from seqrl.policies.tt import TTPolicy


@dataclass(frozen=True)
class Head:
    """One trainable method."""

    config_cls: type
    """Frozen dataclass of hyperparameters with `data_needs()`; its fields become `seqrl train` options."""
    model_cls: type
    """`HeadModel` subclass built as model_cls(config, DataSpec)."""
    policy: Callable[..., Policy]
    """policy(model, num_envs, **options) -> the rollout Policy of a trained model."""
    tags: tuple[str, ...]
    """Hub card tags."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Config fields this head fixes (not options), e.g. RvS's conditioning."""
    train_defaults: dict[str, Any] = field(default_factory=dict)
    """TrainConfig defaults for this head (its paper's optimizer)."""
    policy_options: Optional[type] = None
    """Dataclass of the `seqrl eval` options its policy takes (None: none)."""


RVS_TRAIN = {"lr": 1e-3, "batch_size": 1024, "warmup_steps": 0, "weight_decay": 0.0, "grad_clip": 0.0}
TT_TRAIN = {"lr": 6e-4, "betas": (0.9, 0.95), "weight_decay": 0.1, "grad_clip": 1.0, "batch_size": 256,
            "warmup_steps": 500, "schedule": "cosine",  # the TT paper's optimizer (warmup: ~1 epoch there)
            "window_anchor": "end"}

HEADS: dict[str, Head] = {
    "dt": Head(DTConfig, DecisionTransformer, dt_policy, ("decision-transformer",)),
    "tt": Head(TTConfig, TrajectoryTransformer, TTPolicy, ("trajectory-transformer",), {}, TT_TRAIN,
               PlannerConfig),
    "rvs-r": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "reward-conditioned"), {"conditioning": "reward"},
                  RVS_TRAIN, RewardOptions),
    "rvs-g": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "goal-conditioned"), {"conditioning": "goal"}, RVS_TRAIN,
                  GoalOptions),
    "bc": Head(RvSConfig, RvSModel, RvSPolicy, ("behavior-cloning",), {"conditioning": "none"}, RVS_TRAIN),
}


def get_head(name: str) -> Head:
    if name not in HEADS:
        raise SeqrlError(f"unknown --algo {name!r}; choose from {', '.join(HEADS)}")
    return HEADS[name]


def algo_of(model: HeadModel) -> str:
    """The registry name of a model instance."""
    for name, head in HEADS.items():
        if isinstance(model, head.model_cls) and all(getattr(model.cfg, k) == v for k, v in head.settings.items()):
            return name
    raise SeqrlError(f"not a seqrl model: {type(model).__name__}")


def model_config(name: str, **values: Any) -> Any:
    """The head's config with its fixed settings applied (values that are not its fields are ignored)."""
    head = get_head(name)
    names = {f.name for f in dataclasses.fields(head.config_cls)}
    given = {k: v for k, v in values.items() if k in names and k not in head.settings}
    return head.config_cls(**given, **head.settings)


def policy_option_classes() -> list[type]:
    """Every head's evaluation-option dataclass, once each (the CLI adds their fields to eval and sweep)."""
    return list(dict.fromkeys(h.policy_options for h in HEADS.values() if h.policy_options is not None))


def make_policy(model: HeadModel, num_envs: int, **options: Any) -> Policy:
    """The rollout policy for a loaded model; options given (not None/False) must be ones its head takes."""
    algo = algo_of(model)
    head = get_head(algo)
    given = {k: v for k, v in options.items() if v is not None and v is not False}  # 0 is a value
    allowed = {f.name for f in dataclasses.fields(head.policy_options)} if head.policy_options else set()
    wrong = [k for k in given if k not in allowed]
    if wrong:
        raise SeqrlError(f"{', '.join('--' + k.replace('_', '-') for k in wrong)} does not apply to a {algo} model")
    return head.policy(model, num_envs, **given)
