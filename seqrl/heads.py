"""The one registry: head name -> config class, model class, policy, fixed settings, training defaults.

Adding a head = one model module (a config dataclass with `data_needs()` and a `HeadModel`), one policy
module and one entry here; it then runs through the same trainer, evaluator, checkpoints, Hub card and
CLI. The built-in heads keep their configs in torch-free `*_config` modules and name their model and
policy as "module:attribute", imported on first use, so `seqrl train --help` starts without torch.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Optional

from seqrl.errors import SeqrlError
from seqrl.models.dt_config import DTConfig
from seqrl.models.rvs_config import GoalOptions, RewardOptions, RvSConfig
from seqrl.models.tt_config import PlannerConfig, TTConfig

if TYPE_CHECKING:
    from seqrl.models.base import HeadModel
    from seqrl.policies.base import Policy


def resolve(target: Any) -> Any:
    """An object, or the attribute a "package.module:attribute" string names (imported here)."""
    if not isinstance(target, str):
        return target
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class Head:
    """One trainable method."""

    config_cls: type
    """Frozen dataclass of hyperparameters with `data_needs()`; its fields become `seqrl train` options."""
    model: type | str
    """`HeadModel` subclass built as model(config, DataSpec), or its "module:Class"."""
    policy: Callable[..., "Policy"] | str
    """policy(model, num_envs, **options) -> the rollout Policy of a trained model, or its "module:name"."""
    tags: tuple[str, ...]
    """Hub card tags."""
    settings: dict[str, Any] = field(default_factory=dict)
    """Config fields this head fixes (not options), e.g. RvS's conditioning."""
    train_defaults: dict[str, Any] = field(default_factory=dict)
    """TrainConfig defaults for this head (its paper's optimizer)."""
    policy_options: Optional[type] = None
    """Dataclass of the `seqrl eval` options its policy takes (None: none)."""

    @property
    def model_cls(self) -> type:
        return resolve(self.model)

    @property
    def policy_fn(self) -> Callable[..., "Policy"]:
        return resolve(self.policy)


RVS_TRAIN = {"lr": 1e-3, "batch_size": 1024, "warmup_steps": 0, "weight_decay": 0.0, "grad_clip": 0.0}
TT_TRAIN = {"lr": 6e-4, "betas": (0.9, 0.95), "weight_decay": 0.1, "grad_clip": 1.0, "batch_size": 256,
            "warmup_steps": 500, "schedule": "cosine",  # the TT paper's optimizer (warmup: ~1 epoch there)
            "window_anchor": "end"}

DT, DT_POLICY = "seqrl.models.dt:DecisionTransformer", "seqrl.policies.dt:dt_policy"
TT, TT_POLICY = "seqrl.models.tt:TrajectoryTransformer", "seqrl.policies.tt:TTPolicy"
RVS, RVS_POLICY = "seqrl.models.rvs:RvSModel", "seqrl.policies.rvs:RvSPolicy"

HEADS: dict[str, Head] = {
    "dt": Head(DTConfig, DT, DT_POLICY, ("decision-transformer",)),
    "tt": Head(TTConfig, TT, TT_POLICY, ("trajectory-transformer",), {}, TT_TRAIN, PlannerConfig),
    "rvs-r": Head(RvSConfig, RVS, RVS_POLICY, ("rvs", "reward-conditioned"), {"conditioning": "reward"}, RVS_TRAIN,
                  RewardOptions),
    "rvs-g": Head(RvSConfig, RVS, RVS_POLICY, ("rvs", "goal-conditioned"), {"conditioning": "goal"}, RVS_TRAIN,
                  GoalOptions),
    "bc": Head(RvSConfig, RVS, RVS_POLICY, ("behavior-cloning",), {"conditioning": "none"}, RVS_TRAIN),
}


def get_head(name: str) -> Head:
    if name not in HEADS:
        raise SeqrlError(f"unknown --algo {name!r}; choose from {', '.join(HEADS)}")
    return HEADS[name]


def algo_of(model: "HeadModel") -> str:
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


def make_policy(model: "HeadModel", num_envs: int, **options: Any) -> "Policy":
    """The rollout policy for a loaded model; options given (not None/False) must be ones its head takes."""
    algo = algo_of(model)
    head = get_head(algo)
    given = {k: v for k, v in options.items() if v is not None and v is not False}  # 0 is a value
    allowed = {f.name for f in dataclasses.fields(head.policy_options)} if head.policy_options else set()
    wrong = [k for k in given if k not in allowed]
    if wrong:
        raise SeqrlError(f"{', '.join('--' + k.replace('_', '-') for k in wrong)} does not apply to a {algo} model")
    return head.policy_fn(model, num_envs, **given)
