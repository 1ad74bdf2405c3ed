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
from seqrl.models.tt import TrajectoryTransformer, TTConfig
from seqrl.planning import TTPolicy


@dataclass(frozen=True)
class Head:
    config_cls: type
    model_cls: type
    policy_cls: type
    tags: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)  # config fields this head fixes (not CLI options)
    train_defaults: dict[str, Any] = field(default_factory=dict)  # TrainConfig defaults for this head
    policy_options: tuple[str, ...] = ()  # `seqrl eval` options its policy takes


RVS_TRAIN = {"lr": 1e-3, "batch_size": 1024, "warmup_steps": 0, "weight_decay": 0.0, "grad_clip": 0.0}
TT_TRAIN = {"lr": 6e-4, "betas": (0.9, 0.95), "weight_decay": 0.1, "grad_clip": 1.0, "batch_size": 256,
            "warmup_steps": 500, "schedule": "cosine",  # the TT paper's optimizer (warmup: ~1 epoch there)
            "window_anchor": "end"}  # as measured in the README (the paper's code starts windows at each step)

HEADS: dict[str, Head] = {
    "dt": Head(DTConfig, DecisionTransformer, DTPolicy, ("decision-transformer",)),
    "tt": Head(TTConfig, TrajectoryTransformer, TTPolicy, ("trajectory-transformer",), {}, TT_TRAIN,
               ("beam_width", "horizon", "n_expand", "plan_context", "plan_window")),
    "rvs-r": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "reward-conditioned"), {"conditioning": "reward"},
                  RVS_TRAIN, ("hold_target",)),
    "rvs-g": Head(RvSConfig, RvSModel, RvSPolicy, ("rvs", "goal-conditioned"), {"conditioning": "goal"}, RVS_TRAIN,
                  ("goal",)),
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
    """The rollout policy for a loaded model; options given (not None/False) must be ones its head takes."""
    algo = algo_of(model)
    head = get_head(algo)
    given = {k: v for k, v in options.items() if v is not None and v is not False}  # 0 is a value
    wrong = [k for k in given if k not in head.policy_options]
    if wrong:
        raise SeqrlError(f"{', '.join('--' + k.replace('_', '-') for k in wrong)} does not apply to a {algo} model")
    return head.policy_cls(model, num_envs, **given)
