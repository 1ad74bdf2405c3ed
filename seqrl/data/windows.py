"""Flat episode arrays and the length-weighted window sampler.

A window is anchored at a transition drawn uniformly from all transitions (length-weighted episode
sampling with a uniform position). anchor="end": the window ends there and reaches back K steps,
left-padded at the episode start, as the model sees its history at evaluation. anchor="start" (the DT
paper's code, CORL, the HF blog, and DT's default): the window starts there and is cut at the episode's
end, left-padded. The two weight steps differently: an end-anchored window never holds an episode's last
steps early in the window, so those steps appear in fewer windows; a start-anchored one does the same to
the first steps. Sampling is index arithmetic over flat tensors: no per-sample Python.

Image observations stay uint8 (the model scales them per batch). With frame stacking each frame is stored
once and a step's stack is gathered by index: its last `frame_stack` frames, the episode's first frame
repeated before the start, which is what gymnasium's FrameStackObservation gives (padding "reset").
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch

from seqrl.data.episodes import Episodes, adjacent_runs
from seqrl.data.targets import flat_discounted_values, flat_returns_to_go, hindsight_goal_indices


@dataclass
class Batch:
    """A batch of K-step windows. attention_mask is 1 where a step is real, 0 on left padding."""

    observations: torch.Tensor  # [B, K, obs_dim] float32 raw (the model normalizes), or [B, K, *input_shape] uint8
    actions: torch.Tensor  # [B, K, act_dim] float32, or [B, K] int64 for discrete actions
    rewards: torch.Tensor  # [B, K] float32, raw
    returns_to_go: torch.Tensor  # [B, K] float32, raw
    timesteps: torch.Tensor  # [B, K] int64, step index within the episode
    terminations: torch.Tensor  # [B, K] bool
    attention_mask: torch.Tensor  # [B, K] int64, 1 = valid
    goals: Optional[torch.Tensor] = None  # [B, goal_dim] hindsight goal (RvS-G): a future step's achieved goal, or
    #                                      its whole observation where the data has no goals; None otherwise
    values: Optional[torch.Tensor] = None  # [B, K] float32 discounted value of the steps after each step (TT),
    #                                       with the termination penalty in the rewards; None otherwise

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                        for f in fields(self)})


MAX_FRAME_RUNS = 64  # more separate buffers than this: image frames are copied into one array instead


class Frames:
    """uint8 image frames [N, *frame] of all episodes, gathered by flat index without copying the dataset.

    Frames loaded from a saved dataset stay views of the memory-mapped Arrow file (one run per record
    batch), so a dataset larger than RAM trains, paging in the frames each batch reads. Frames in many
    separate arrays (e.g. just collected) are copied into one.
    """

    def __init__(self, episodes: list[np.ndarray]):
        runs = adjacent_runs(episodes)
        if len(runs) > MAX_FRAME_RUNS:
            runs = [np.concatenate(runs)]
        with warnings.catch_warnings():  # read-only memory: frames are only ever gathered, never written
            warnings.simplefilter("ignore", UserWarning)
            self.runs = [torch.from_numpy(r) for r in runs]
        lengths = torch.tensor([len(r) for r in runs])
        self.ends = torch.cumsum(lengths, 0)  # [R] exclusive flat end of each run
        self.shape = (int(self.ends[-1]), *runs[0].shape[1:])
        self.dtype = torch.uint8

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> torch.Tensor:
        """Frames at flat indices idx [...] -> [..., *frame]."""
        if len(self.runs) == 1:
            return self.runs[0][idx]
        run = torch.bucketize(idx, self.ends, right=True)  # [...] which run holds each index
        out = torch.empty((*idx.shape, *self.shape[1:]), dtype=self.dtype)
        start = 0
        for r, frames in enumerate(self.runs):
            hit = run == r
            out[hit] = frames[idx[hit] - start]
            start = int(self.ends[r])
        return out


class FlatEpisodes:
    """All episodes laid end to end as tensors, with per-step episode bounds.

    With a `discount`, also each step's discounted value (TT's value token), computed from rewards in
    which a terminating step gets `termination_penalty` added.
    """

    def __init__(self, data: Episodes, discount: Optional[float] = None, termination_penalty: float = 0.0):
        eps = data.episodes
        lengths = np.array([len(e["rewards"]) for e in eps], dtype=np.int64)
        self.ends = np.cumsum(lengths)  # [E] exclusive
        self.starts = self.ends - lengths  # [E]
        cat = lambda k: np.concatenate([e[k] for e in eps])  # noqa: E731
        if eps[0]["observations"].dtype == np.uint8:
            self.observations: torch.Tensor | Frames = Frames([e["observations"] for e in eps])  # [N, *frame]
        else:
            self.observations = torch.from_numpy(cat("observations").astype(np.float32))  # [N, obs_dim]
        self.frame_stack = int(data.metadata.get("frame_stack", 1))  # frames per observation a window holds
        actions = cat("actions")
        self.actions = torch.from_numpy(actions.astype(np.int64 if actions.ndim == 1 else np.float32))
        rewards = cat("rewards").astype(np.float64)
        self.rewards = torch.from_numpy(rewards.astype(np.float32))  # [N]
        rtg = cat("returns_to_go") if "returns_to_go" in eps[0] else flat_returns_to_go(rewards, self.ends)
        self.returns_to_go = torch.from_numpy(rtg.astype(np.float32))  # [N] relabelled where the data says so
        self.terminations = torch.from_numpy(cat("terminations").astype(bool))  # [N]
        self.discount, self.termination_penalty = discount, termination_penalty
        self.values = None if discount is None else torch.from_numpy(flat_discounted_values(
            rewards + termination_penalty * self.terminations.numpy(), self.ends, discount).astype(np.float32))  # [N]
        episode_of = np.repeat(np.arange(len(eps)), lengths)
        self.episode_start = torch.from_numpy(self.starts[episode_of])  # [N] flat index of the step's episode start
        self.episode_end = torch.from_numpy(self.ends[episode_of])  # [N] exclusive end of the step's episode
        self.timesteps = torch.arange(len(rewards)) - self.episode_start  # [N]
        # what a hindsight goal is made of: the achieved goal where the env has one, else the observation
        self.goal_source = torch.from_numpy(cat("achieved_goal").astype(np.float32)) if data.has_goals \
            else self.observations  # [N, goal_dim]

    def __len__(self) -> int:
        return len(self.rewards)

    def stacked_observations(self, idx: torch.Tensor) -> torch.Tensor:
        """Observations at flat indices idx [...]: [..., *obs], or [..., frame_stack, *obs] with frames
        before the episode start replaced by its first frame."""
        if self.frame_stack == 1:
            return self.observations[idx]
        back = torch.arange(self.frame_stack - 1, -1, -1)  # [S]: S-1 ... 0
        frames = torch.maximum(idx[..., None] - back, self.episode_start[idx][..., None])  # [..., S]
        return self.observations[frames]

    def windows(self, last: torch.Tensor, context_len: int, first: Optional[torch.Tensor] = None) -> Batch:
        """Windows of `context_len` steps ending at flat indices `last` ([B] int64), left-padded; steps
        before `first` ([B], default: the episode start) count as padding too."""
        offsets = torch.arange(context_len - 1, -1, -1)  # [K]: K-1 ... 0
        idx = last[:, None] - offsets[None, :]  # [B, K]
        lo = self.episode_start[last] if first is None else torch.maximum(self.episode_start[last], first)
        valid = idx >= lo[:, None]  # [B, K]
        idx = torch.where(valid, idx, last[:, None])  # padded slots read a real row, then get zeroed
        m = valid.to(torch.float32)
        obs = self.stacked_observations(idx)
        obs = obs * valid.view(*valid.shape, *[1] * (obs.ndim - 2)).to(obs.dtype)
        if self.actions.ndim == 1:
            act = self.actions[idx] * valid
        else:
            act = self.actions[idx] * m[..., None]
        return Batch(
            observations=obs,
            actions=act,
            rewards=self.rewards[idx] * m,
            returns_to_go=self.returns_to_go[idx] * m,
            timesteps=self.timesteps[idx] * valid,
            terminations=self.terminations[idx] & valid,
            attention_mask=valid.to(torch.int64),
            values=None if self.values is None else self.values[idx] * m,
        )


class WindowSampler:
    """Draws batches of windows with its own torch.Generator, so a resumed run draws the same batches."""

    def __init__(self, flat: FlatEpisodes, context_len: int, batch_size: int, seed: int,
                 weights: Optional[torch.Tensor] = None, hindsight_goals: bool = False, anchor: str = "end"):
        if anchor not in ("end", "start"):
            raise ValueError(f"anchor must be end or start; got {anchor!r}")
        self.anchor = anchor  # end: the drawn step ends the window; start: it starts it (the HF blog's sampling)
        self.flat = flat
        self.context_len = context_len
        self.batch_size = batch_size
        self.weights = weights  # [N] optional per-step sampling weights (e.g. %BC filtering); None = uniform
        self.hindsight_goals = hindsight_goals
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self) -> Batch:
        if self.weights is None:
            last = torch.randint(len(self.flat), (self.batch_size,), generator=self.generator)
        else:
            last = torch.multinomial(self.weights, self.batch_size, replacement=True, generator=self.generator)
        if self.anchor == "start":  # the drawn step starts the window, cut at the episode's end, left-padded
            first = last
            last = torch.minimum(first + self.context_len - 1, self.flat.episode_end[first] - 1)
            batch = self.flat.windows(last, self.context_len, first)
        else:
            batch = self.flat.windows(last, self.context_len)
        if self.hindsight_goals:
            u = torch.rand(self.batch_size, generator=self.generator, dtype=torch.float64)
            goal = hindsight_goal_indices(last.numpy(), self.flat.episode_end[last].numpy(), u.numpy())
            batch.goals = self.flat.goal_source[torch.from_numpy(goal)]
        return batch

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.generator.set_state(state["generator"])
