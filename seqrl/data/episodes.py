"""The episode schema (Minari field names), stored with Hugging Face `datasets`, and its validation.

One row per episode:
    observations  [T, obs_dim] float32 (one-hot for a Discrete observation space), or [T, *frame] uint8 images
                  ([H, W], [C, H, W] or [H, W, C]); with `frame_stack` in the metadata, each frame once (the env's
                  stack of the last frame_stack frames is rebuilt by index)
    actions       [T, act_dim] float32, or [T] int64 for discrete actions
    rewards       [T] float32 (raw)
    terminations  [T] bool  (the MDP ended: no bootstrapping past it)
    truncations   [T] bool  (a time limit cut the episode)
optionally `returns_to_go` [T] float32 (relabelled targets, e.g. by ESPER; default: computed from
rewards), `final_observation` [*obs] (the observation the last action led to, which Minari keeps
as the T+1-th), and, for goal-conditioned envs (dict observations as gymnasium-robotics uses them):
    achieved_goal [T, goal_dim] float32, desired_goal [T, goal_dim] float32
plus `metadata.json`: env id and kwargs, observation/action spaces, reference returns, source.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from seqrl.errors import SeqrlError
from seqrl.files import read_json_object

FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")
GOAL_FIELDS = ("achieved_goal", "desired_goal")  # optional, both or neither
FINAL_OBSERVATION = "final_observation"  # optional, in every episode or none: one observation after the last step
IMAGE_DIMS = (2, 3)  # per-step dimensions of an image observation: [H, W], or [C, H, W] / [H, W, C]
METADATA_FILE = "metadata.json"


@dataclass
class Episodes:
    """A list of episodes (dicts of numpy arrays keyed by FIELDS) and the dataset's metadata."""

    episodes: list[dict[str, np.ndarray]]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def returns(self) -> np.ndarray:
        """Undiscounted return of each episode.  [E]"""
        return np.array([float(np.sum(e["rewards"], dtype=np.float64)) for e in self.episodes])

    @property
    def lengths(self) -> np.ndarray:
        """Number of steps of each episode.  [E]"""
        return np.array([len(e["rewards"]) for e in self.episodes], dtype=np.int64)

    @property
    def has_goals(self) -> bool:
        return len(self.episodes) > 0 and all(k in self.episodes[0] for k in GOAL_FIELDS)

    @property
    def has_final_observations(self) -> bool:
        return len(self.episodes) > 0 and all(FINAL_OBSERVATION in e for e in self.episodes)

    @property
    def discrete(self) -> bool:
        return self.metadata.get("action_space", {}).get("type") == "Discrete" or (
            len(self.episodes) > 0 and self.episodes[0]["actions"].ndim == 1)

    # ------------------------------------------------------------------ storage

    def save(self, path: str | os.PathLike) -> Path:
        """Write as an Arrow dataset + metadata.json; the directory appears only once complete."""
        import datasets

        validate(self)
        path = Path(path)
        if path.exists():
            raise SeqrlError(f"{path} already exists; choose another --out or remove it")
        obs = self.episodes[0]["observations"]
        act = self.episodes[0]["actions"]
        features = datasets.Features({
            "observations": array_feature(obs.shape[1:], "uint8" if obs.dtype == np.uint8 else "float32"),
            "actions": (datasets.Sequence(datasets.Value("int64")) if act.ndim == 1
                        else datasets.Array2D(shape=(None, act.shape[1]), dtype="float32")),
            "rewards": datasets.Sequence(datasets.Value("float32")),
            "terminations": datasets.Sequence(datasets.Value("bool")),
            "truncations": datasets.Sequence(datasets.Value("bool")),
        })
        names = FIELDS + (GOAL_FIELDS if self.has_goals else ())
        for k in GOAL_FIELDS if self.has_goals else ():
            features[k] = datasets.Array2D(shape=(None, self.episodes[0][k].shape[1]), dtype="float32")
        if "returns_to_go" in self.episodes[0]:
            names += ("returns_to_go",)
            features["returns_to_go"] = datasets.Sequence(datasets.Value("float32"))
        if self.has_final_observations:
            names += (FINAL_OBSERVATION,)
            final = self.episodes[0][FINAL_OBSERVATION]
            features[FINAL_OBSERVATION] = (datasets.Sequence(datasets.Value("float32")) if final.ndim == 1
                                           else array_feature(final.shape[1:], "uint8", final.shape[0]))
        columns = {k: [e[k] for e in self.episodes] for k in names}
        ds = datasets.Dataset.from_dict(columns, features=features)
        datasets.disable_progress_bars()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            ds.save_to_disk(str(tmp / "episodes"))
            (tmp / METADATA_FILE).write_text(json.dumps(self.metadata, indent=2))
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Episodes":
        """Read a directory written by `save`."""
        import datasets

        path = Path(path)
        if not (path / METADATA_FILE).is_file():
            raise SeqrlError(f"{path} is not a seqrl dataset (no {METADATA_FILE})")
        try:
            ds = datasets.load_from_disk(str(path / "episodes")).with_format("numpy")
        except Exception as e:  # a missing, cut-off or garbage Arrow file: pyarrow, datasets and OS errors
            raise SeqrlError(f"{path / 'episodes'} is missing or corrupt (not a readable Arrow dataset: "
                             f"{type(e).__name__})") from None
        images = ds.features["observations"].dtype == "uint8"  # read from the Arrow buffer, not as int64 lists
        cols = {k: ds[k] for k in stored_fields(ds.column_names) if not (images and k == "observations")}
        episodes = [episode_arrays({k: v[i] for k, v in cols.items()}) for i in range(len(ds))]
        if images:
            frames = arrow_frames(ds.data.column("observations"), ds.features["observations"].shape[1:])
            for ep, obs in zip(episodes, frames):
                ep["observations"] = obs
        return cls(episodes, read_json_object(path / METADATA_FILE))

    def summary(self) -> dict[str, Any]:
        """Counts and return statistics (normalized where reference returns are known)."""
        from seqrl.data.scores import normalized_score

        r = self.returns
        lo, hi = self.metadata.get("ref_min_return"), self.metadata.get("ref_max_return")
        out: dict[str, Any] = {
            "env_id": self.metadata.get("env_id"),
            "episodes": len(self),
            "transitions": int(self.lengths.sum()),
            "terminated_episodes": int(sum(bool(e["terminations"][-1]) for e in self.episodes)),
            "return_min": float(r.min()), "return_mean": float(r.mean()), "return_max": float(r.max()),
            "length_mean": float(self.lengths.mean()),
        }
        if lo is not None and hi is not None:
            for k in ("min", "mean", "max"):
                out[f"normalized_{k}"] = normalized_score(out[f"return_{k}"], lo, hi)
        return out


OPTIONAL_FIELDS = (*GOAL_FIELDS, "returns_to_go", FINAL_OBSERVATION)
FIELD_DTYPES = {"observations": np.float32, "rewards": np.float32, "terminations": bool, "truncations": bool,
                "achieved_goal": np.float32, "desired_goal": np.float32, "returns_to_go": np.float32,
                FINAL_OBSERVATION: np.float32}  # actions: float32 if continuous, integers as stored


def observation_array(x: Any) -> np.ndarray:
    """Stored observations as the schema keeps them: uint8 images as they are, everything else float32."""
    a = np.asarray(x)
    return a if a.dtype == np.uint8 and a.ndim > 2 else a.astype(np.float32)


def stored_fields(columns: list[str]) -> tuple[str, ...]:
    """The schema's fields among a table's column names, in schema order."""
    return FIELDS + tuple(k for k in OPTIONAL_FIELDS if k in columns)


def arrow_frames(column: Any, frame_shape: tuple[int, ...]) -> list[np.ndarray]:
    """Each episode's uint8 frames [T, *frame_shape] from a stored image column (a pyarrow ChunkedArray of
    nested lists): views of the Arrow buffer, which `datasets` memory-maps from disk."""
    import pyarrow as pa

    out = []
    for chunk in column.chunks:
        lists = chunk.storage if isinstance(chunk, pa.ExtensionArray) else chunk
        starts = np.asarray(lists.offsets) - lists.offsets[0].as_py()  # [E + 1] step offsets within the chunk
        values = lists
        while not pa.types.is_primitive(values.type):
            values = values.flatten()
        frames = values.to_numpy(zero_copy_only=False).reshape(-1, *frame_shape)
        out += [frames[a:b] for a, b in zip(starts[:-1], starts[1:])]
    return out


def array_feature(shape: tuple[int, ...], dtype: str, first: Optional[int] = None) -> Any:
    """The `datasets` feature of an array [first (None: any length), *shape]."""
    import datasets

    kinds = {1: datasets.Array2D, 2: datasets.Array3D, 3: datasets.Array4D}
    return kinds[len(shape)](shape=(first, *shape), dtype=dtype)


def is_image_field(key: str, value: Any) -> bool:
    """An image field of a stored episode: integer observations with 2+ dimensions per step (a final
    observation: 2+ dimensions)."""
    a = np.asarray(value)
    per_step = a.ndim - 1 if key == "observations" else a.ndim if key == FINAL_OBSERVATION else 0
    return per_step >= 2 and a.dtype.kind in "iu"


def episode_arrays(row: dict[str, Any]) -> dict[str, np.ndarray]:
    """One stored episode's fields (arrays or nested lists) as numpy arrays in the schema's dtypes (images
    stay uint8)."""
    ep = {k: np.asarray(v, dtype=FIELD_DTYPES.get(k)) for k, v in row.items() if not is_image_field(k, v)}
    ep.update({k: np.asarray(v).astype(np.uint8) for k, v in row.items() if is_image_field(k, v)})
    if ep["actions"].dtype.kind == "f":
        ep["actions"] = ep["actions"].astype(np.float32)
    return ep


def adjacent_runs(arrays: list[np.ndarray]) -> list[np.ndarray]:
    """The arrays grouped into runs that lie end to end in one buffer (as the image frames `Episodes.load`
    maps from the Arrow file do, one run per record batch), each run one view [n, *shape] without a copy;
    arrays in no common buffer come back one run each."""
    runs: list[list[np.ndarray]] = []
    for a in arrays:
        last = runs[-1][-1] if runs else None
        if last is not None and a.flags.c_contiguous and last.flags.c_contiguous and a.dtype == last.dtype \
                and a.shape[1:] == last.shape[1:] and a.ctypes.data == last.ctypes.data + last.nbytes \
                and a.base is not None and a.base is last.base:
            runs[-1].append(a)
        else:
            runs.append([a])
    return [run[0] if len(run) == 1 else _spanning_view(run) for run in runs]


def _spanning_view(run: list[np.ndarray]) -> np.ndarray:
    """One read-only view over `run`, consecutive slices of the same base array (checked by the caller)."""
    first = run[0]
    return np.lib.stride_tricks.as_strided(first, (sum(len(a) for a in run), *first.shape[1:]), first.strides,
                                           writeable=False)


def stack_frames(frames: np.ndarray, stack: int) -> np.ndarray:
    """One episode's frames [T, *frame] -> the env's stacks [T, stack, *frame] (FrameStackObservation with
    padding "reset": before the start, the first frame); stack 1 returns the frames unchanged."""
    if stack == 1:
        return frames
    index = np.maximum(np.arange(len(frames))[:, None] - np.arange(stack - 1, -1, -1), 0)  # [T, stack]
    return frames[index]


def merge_episodes(parts: list[Episodes]) -> Episodes:
    """Concatenate datasets of the same env and spaces (metadata of the first, sources listed)."""
    if not parts:
        raise SeqrlError("nothing to merge")
    first = parts[0].metadata
    for i, p in enumerate(parts[1:], 1):
        for key in ("env_id", "observation_space", "action_space"):
            if p.metadata.get(key) != first.get(key):
                raise SeqrlError(f"dataset {i} has a different {key} ({p.metadata.get(key)!r}) than dataset 0 "
                                 f"({first.get(key)!r})")
    md = {**first, "source": " + ".join(str(p.metadata.get("source", "?")) for p in parts)}
    episodes = [e for p in parts for e in p.episodes]
    if not all(p.has_final_observations for p in parts):  # kept only where every episode has one
        episodes = [{k: v for k, v in e.items() if k != FINAL_OBSERVATION} for e in episodes]
    return Episodes(episodes, md)


def check_observations(episode: int, obs: np.ndarray) -> None:
    """A vector per step, or a uint8 image of 2 or 3 dimensions per step."""
    step = obs.shape[1:]
    if len(step) == 1:
        return
    if len(step) not in IMAGE_DIMS:
        raise SeqrlError(f"episode {episode}: field 'observations' has per-step shape {step}; seqrl takes a vector "
                         "[obs_dim] or an image [H, W], [C, H, W] or [H, W, C] per step")
    if obs.dtype != np.uint8:
        raise SeqrlError(f"episode {episode}: field 'observations' holds images of per-step shape {step} as "
                         f"{obs.dtype}; image observations must be uint8 frames (0-255)")


def validate(data: Episodes, observation_space: Optional[dict] = None, action_space: Optional[dict] = None) -> None:
    """Raise SeqrlError naming the episode and field of the first problem found.

    Checks: at least one episode, no empty episodes, all fields present with matching lengths,
    finite values, vector or uint8 image observations, one observation/action shape throughout, and agreement
    with the given spaces
    (JSON descriptions from `seqrl.envs.space_to_json`; default: the dataset's metadata).
    """
    if len(data.episodes) == 0:
        raise SeqrlError("dataset has no episodes")
    observation_space = observation_space or data.metadata.get("observation_space")
    action_space = action_space or data.metadata.get("action_space")
    first = data.episodes[0]

    stack = int(data.metadata.get("frame_stack", 1))

    def expected(key: str, space: Optional[dict]) -> tuple[tuple, str]:
        if space and space.get("type") == "Box":
            shape = tuple(space["shape"])
            if key == "observations" and stack > 1:  # one frame of the env's stack per step
                return shape[1:], f"the env's observation space is {shape}, a stack of {stack} frames stored once each"
            return shape, f"the env's {key.rstrip('s')} space is {shape}"
        if space and space.get("type") == "Discrete" and key == "observations":
            return (space["n"],), f"observations of a Discrete({space['n']}) space are stored one-hot"
        shape = np.shape(first.get(key))[1:]
        return shape, f"episode 0 has per-step shape {shape}"

    obs_shape, obs_why = expected("observations", observation_space)
    act_shape, act_why = expected("actions", action_space)
    for i, ep in enumerate(data.episodes):
        for k in FIELDS:
            if k not in ep:
                raise SeqrlError(f"episode {i}: field '{k}' is missing")
        n = len(ep["rewards"])
        if n == 0:
            raise SeqrlError(f"episode {i}: empty episode (0 steps)")
        goal_keys = tuple(k for k in GOAL_FIELDS if k in ep)
        if goal_keys and len(goal_keys) != len(GOAL_FIELDS) or bool(goal_keys) != data.has_goals:
            raise SeqrlError(f"episode {i}: fields 'achieved_goal' and 'desired_goal' must be given together "
                             "and in every episode")
        for k in FIELDS + goal_keys + (("returns_to_go",) if "returns_to_go" in ep else ()):
            if len(ep[k]) != n:
                raise SeqrlError(f"episode {i}: field '{k}' has {len(ep[k])} steps but 'rewards' has {n}")
        for k in ("observations", "actions", "rewards") + goal_keys:
            a = np.asarray(ep[k])
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                bad = int(np.argwhere(~np.isfinite(a))[0][0])
                raise SeqrlError(f"episode {i}: field '{k}' has a NaN or inf value at step {bad}")
        if (FINAL_OBSERVATION in ep) != (FINAL_OBSERVATION in first):
            raise SeqrlError(f"episode {i}: field '{FINAL_OBSERVATION}' must be in every episode or in none")
        if FINAL_OBSERVATION in ep and (np.shape(ep[FINAL_OBSERVATION]) != np.shape(ep["observations"])[1:]
                                        or not np.isfinite(ep[FINAL_OBSERVATION]).all()):
            raise SeqrlError(f"episode {i}: field '{FINAL_OBSERVATION}' must be one finite observation of shape "
                             f"{np.shape(ep['observations'])[1:]}; got shape {np.shape(ep[FINAL_OBSERVATION])}")
        check_observations(i, np.asarray(ep["observations"]))
        if np.shape(ep["observations"])[1:] != obs_shape:
            raise SeqrlError(f"episode {i}: field 'observations' has per-step shape {np.shape(ep['observations'])[1:]}"
                             f", expected {obs_shape}: {obs_why}")
        if np.shape(ep["actions"])[1:] != act_shape:
            raise SeqrlError(f"episode {i}: field 'actions' has shape {np.shape(ep['actions'])}, "
                             f"expected [T{''.join(', ' + str(d) for d in act_shape)}]: {act_why}")
        if ep["terminations"][:-1].any() or ep["truncations"][:-1].any():
            raise SeqrlError(f"episode {i}: 'terminations'/'truncations' is set before the last step")
    if action_space and action_space.get("type") == "Discrete":
        for i, ep in enumerate(data.episodes):
            a = np.asarray(ep["actions"])
            if a.ndim != 1 or (a.dtype.kind == "f" and not np.all(a == np.round(a))) or a.min() < 0 \
                    or a.max() >= action_space["n"]:
                raise SeqrlError(f"episode {i}: field 'actions' must be integers in [0, {action_space['n']}) "
                                 f"for a Discrete({action_space['n']}) action space")
