"""Importers: D4RL HDF5, Minari, the Hub DT schema (Parquet or repo id), and seqrl's own format.

Each returns `Episodes` with termination and truncation kept apart. `load_source` picks the importer
from what SRC looks like.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Optional

import numpy as np

from seqrl.data.episodes import METADATA_FILE, Episodes, observation_array, validate
from seqrl.data.scores import reference_returns
from seqrl.data.sharing import HUB_DATA, HUB_METADATA, is_hub_layout, load_hub_layout
from seqrl.errors import SeqrlError

# D4RL task prefix -> the gymnasium env with the same observation and action spaces (D4RL's ant has 111
# observation dims, which no plain Ant-v5 has: pass --env for it)
D4RL_TASKS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5",
              "walker": "Walker2d-v5"}


def guess_env_id(name: str) -> Optional[str]:
    """'hopper-medium-replay-v2' -> 'Hopper-v5' (gymnasium's MuJoCo env with the same spaces)."""
    m = re.match(r"([a-z0-9]+)[-_]", Path(name).name.lower())
    return D4RL_TASKS.get(m.group(1)) if m else None


def complete_metadata(metadata: dict[str, Any], env_id: Optional[str]) -> dict[str, Any]:
    """Fill env id, spaces and reference returns where they are missing (from gymnasium where it knows the env)."""
    md = dict(metadata)
    if env_id:
        md["env_id"] = env_id
    env_id = md.get("env_id")
    md.setdefault("env_kwargs", {})
    if env_id and ("observation_space" not in md or "action_space" not in md):
        import gymnasium as gym

        from seqrl.envs import space_to_json
        try:
            env = gym.make(env_id, **md["env_kwargs"])
            md.setdefault("observation_space", space_to_json(env.observation_space))
            md.setdefault("action_space", space_to_json(env.action_space))
            if env.spec is not None and env.spec.max_episode_steps:
                md.setdefault("max_episode_steps", env.spec.max_episode_steps)
            env.close()
        except (gym.error.Error, ImportError, TypeError, SeqrlError):
            pass  # env not installed here: the data is still usable, shapes come from the data
    lo, hi = reference_returns(env_id)
    if md.get("ref_min_return") is None and lo is not None:
        md["ref_min_return"], md["ref_max_return"] = lo, hi
    return md


def with_frame_stack(md: dict[str, Any], episodes: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """The metadata with `frame_stack` set where the env's observations are stacks [S, *frame] and the data
    stores one frame per step (stored whole stacks need no restacking)."""
    space = md.get("observation_space") or {}
    shape = tuple(space.get("shape", ()))
    if episodes and len(shape) > 2 and episodes[0]["observations"].shape[1:] == shape[1:]:
        return {**md, "frame_stack": shape[0]}
    return md


def split_flat(observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminals: np.ndarray,
               timeouts: np.ndarray) -> list[dict[str, np.ndarray]]:
    """Cut flat D4RL-style arrays into episodes at terminals | timeouts.

    A trailing run with neither flag is kept as a truncated episode (the file was cut mid-episode).
    """
    terminals = np.asarray(terminals, bool).ravel()
    timeouts = np.asarray(timeouts, bool).ravel()
    ends = np.flatnonzero(terminals | timeouts) + 1
    if len(ends) == 0 or ends[-1] != len(rewards):
        ends = np.append(ends, len(rewards))
    starts = np.concatenate([[0], ends[:-1]])
    episodes = []
    if len(rewards) == 0:
        raise SeqrlError("the file holds no transitions")
    for s, e in zip(starts, ends):
        term = terminals[s:e].copy()
        trunc = timeouts[s:e].copy() & ~term
        if not term[-1] and not trunc[-1]:
            trunc[-1] = True
        episodes.append({
            "observations": observation_array(observations[s:e]),
            "actions": np.asarray(actions[s:e]),
            "rewards": np.asarray(rewards[s:e], np.float32).ravel(),
            "terminations": term,
            "truncations": trunc,
        })
    return episodes


def load_d4rl_hdf5(path: str | Path, env_id: Optional[str] = None) -> Episodes:
    """A D4RL HDF5 file: `observations, actions, rewards, terminals, timeouts` (flat, episodes back to back)."""
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SeqrlError(f"cannot read {path} as HDF5: {e}") from None
    with f:
        missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
        if missing:
            raise SeqrlError(f"{path}: not a D4RL file, missing field(s) {', '.join(missing)}")
        fields = ("observations", "actions", "rewards", "terminals") + (("timeouts",) if "timeouts" in f else ())
        for k in fields:
            if not isinstance(f[k], h5py.Dataset):
                raise SeqrlError(f"{path}: field '{k}' is a group, not an array")
            if f[k].ndim == 0 or f[k].dtype.kind not in "biuf":
                raise SeqrlError(f"{path}: field '{k}' must be a numeric array with one row per step; "
                                 f"got shape {f[k].shape}, dtype {f[k].dtype}")
        n = len(f["rewards"])
        if n == 0:
            raise SeqrlError(f"{path} holds no transitions")
        for k in ("observations", "actions", "terminals") + (("timeouts",) if "timeouts" in f else ()):
            if len(f[k]) != n:
                raise SeqrlError(f"{path}: field '{k}' has {len(f[k])} rows but 'rewards' has {n}")
        timeouts = f["timeouts"][:] if "timeouts" in f else np.zeros(n, bool)
        episodes = split_flat(f["observations"][:], f["actions"][:], f["rewards"][:], f["terminals"][:], timeouts)
        following = f.get("next_observations")
        if isinstance(following, h5py.Dataset) and following.shape == f["observations"].shape:
            ends = np.cumsum([len(e["rewards"]) for e in episodes]) - 1
            for ep, last in zip(episodes, np.asarray(following[:])[ends]):
                ep["final_observation"] = observation_array(last[None])[0]
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    env_id = env_id or attrs.get("env_id") or guess_env_id(path.name)
    md = complete_metadata({"source": str(path), "format": "d4rl-hdf5"}, env_id)
    return Episodes(episodes, with_frame_stack(md, episodes))


def load_hub_dt_table(table: Any, source: str, env_id: Optional[str] = None) -> Episodes:
    """Rows in the schema of `edbeeching/decision_transformer_gym_replay`: observations, actions, rewards, dones.

    `dones` marks terminations; an episode whose last step is not done was cut by the time limit.
    """
    cols = set(table.column_names)
    missing = [k for k in ("observations", "actions", "rewards", "dones") if k not in cols]
    if missing:
        raise SeqrlError(f"{source}: not in the Hub DT schema, missing column(s) {', '.join(missing)}")
    episodes = []
    for i, row in enumerate(table.to_pylist() if hasattr(table, "to_pylist") else table):
        dones = np.asarray(row["dones"], bool)
        if len(dones) == 0:
            raise SeqrlError(f"{source}: episode {i}: empty episode (0 steps)")
        term = dones.copy()
        term[:-1] = False
        if dones[:-1].any():
            raise SeqrlError(f"{source}: episode {i}: field 'dones' is set before the last step")
        trunc = np.zeros_like(term)
        trunc[-1] = not term[-1]
        episodes.append({"observations": observation_array(row["observations"]),
                         "actions": np.asarray(row["actions"], np.float32),
                         "rewards": np.asarray(row["rewards"], np.float32).ravel(),
                         "terminations": term, "truncations": trunc})
    md = complete_metadata({"source": source, "format": "hub-dt"}, env_id or guess_env_id(source.split(":")[-1]))
    return Episodes(episodes, md)


def load_parquet(path: str | Path, env_id: Optional[str] = None) -> Episodes:
    """A local Parquet file in the Hub DT schema."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(str(path))
    except Exception as e:  # pyarrow raises several types for unreadable files
        raise SeqrlError(f"cannot read {path} as Parquet: {e}") from None
    return load_hub_dt_table(table, str(path), env_id)


def looks_like_minari_id(src: str) -> bool:
    """Minari ids are namespace/env/name-vN (two slashes or more), or an old flat name-vN."""
    return src.count("/") >= 2 or ("/" not in src and re.search(r"-v\d+$", src) is not None)


def download_minari(dataset_id: str, env_id: Optional[str]) -> Episodes:
    """A Minari dataset that is not local, fetched with Minari's own API (a one-line error offline)."""
    try:
        import minari

        minari.download_dataset(dataset_id)
    except Exception as e:  # no network, unknown id, no remote configured
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SeqrlError(f"Minari dataset {dataset_id!r} is not downloaded here and could not be fetched ({reason}); "
                         f"on a machine with a network run `minari download {dataset_id}`") from None
    return load_minari(dataset_id, env_id)


def load_hub_dataset(spec: str, env_id: Optional[str] = None) -> Episodes:
    """A Hub dataset id, `REPO[:CONFIG]`: one `seqrl data push` wrote (seqrl_dataset.json beside the Parquet),
    or one in the DT schema, e.g. edbeeching/decision_transformer_gym_replay:hopper-medium-v2."""
    import datasets
    from huggingface_hub import snapshot_download

    repo, _, name = spec.partition(":")
    try:
        local = Path(snapshot_download(repo, repo_type="dataset", allow_patterns=[HUB_METADATA, HUB_DATA]))
    except Exception:  # offline or not there: datasets' own loader below says which
        local = None
    if local is not None and is_hub_layout(local):
        return load_hub_layout(local, spec)
    try:
        ds = datasets.load_dataset(repo, name or None, split="train")
    except Exception as e:  # offline, unknown repo, unknown config: all end here
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SeqrlError(f"cannot load Hub dataset {spec!r}: {reason}") from None
    return load_hub_dt_table(ds.data.table if hasattr(ds, "data") else ds, spec, env_id or guess_env_id(name or repo))


def load_minari(dataset_id: str, env_id: Optional[str] = None) -> Episodes:
    """A local Minari dataset (observations carry T+1 entries there; the final one is dropped)."""
    import gymnasium as gym
    import minari

    try:
        ds = minari.load_dataset(dataset_id)
    except Exception as e:  # minari raises FileNotFoundError, ValueError, ...
        raise SeqrlError(f"cannot load Minari dataset {dataset_id!r}: {e}") from None
    episodes = []
    space = ds.spec.observation_space
    goal_env = isinstance(space, gym.spaces.Dict)
    if goal_env and not {"observation", "achieved_goal", "desired_goal"} <= set(space.spaces):
        raise SeqrlError(f"Minari dataset {dataset_id!r}: dict observations need the keys observation, "
                         f"achieved_goal and desired_goal; got {', '.join(space.spaces)}")
    for ep in ds.iterate_episodes():
        t = len(ep.rewards)
        obs = ep.observations
        record = {"observations": observation_array((obs["observation"] if goal_env else obs)[:t]),
                  "actions": np.asarray(ep.actions), "rewards": np.asarray(ep.rewards, np.float32),
                  "terminations": np.asarray(ep.terminations, bool), "truncations": np.asarray(ep.truncations, bool)}
        if goal_env:
            record["achieved_goal"] = np.asarray(obs["achieved_goal"][:t], np.float32)
            record["desired_goal"] = np.asarray(obs["desired_goal"][:t], np.float32)
        observations = obs["observation"] if goal_env else obs
        if len(observations) == t + 1:
            record["final_observation"] = observation_array(observations[t:t + 1])[0]
        episodes.append(record)
    md: dict[str, Any] = {"source": dataset_id, "format": "minari"}
    spec_env = ds.spec.env_spec
    if spec_env is not None:
        md["env_id"] = spec_env.id
        md["env_kwargs"] = dict(spec_env.kwargs or {})
        md["max_episode_steps"] = spec_env.max_episode_steps
    from seqrl.envs import space_to_json
    md["observation_space"] = space_to_json(space["observation"] if goal_env else space)
    if goal_env:
        md["goal_space"] = space_to_json(space["desired_goal"])
    md["action_space"] = space_to_json(ds.spec.action_space)
    storage_md = ds.storage.metadata
    if storage_md.get("ref_min_score") is not None:
        md["ref_min_return"] = float(storage_md["ref_min_score"])
        md["ref_max_return"] = float(storage_md["ref_max_score"])
    return Episodes(episodes, with_frame_stack(complete_metadata(md, env_id), episodes))


def load_source(src: str, env_id: Optional[str] = None) -> Episodes:
    """Load any supported SRC and validate it (errors name the episode and field)."""
    if not src:
        raise SeqrlError("no dataset given (--dataset)")
    path = Path(src)
    if path.is_dir() and is_hub_layout(path):
        data = load_hub_layout(path, src)
        if env_id:
            data.metadata["env_id"] = env_id
    elif path.is_dir() and (path / METADATA_FILE).is_file():
        data = Episodes.load(path)
        if env_id:
            data.metadata["env_id"] = env_id
    elif path.suffix in (".hdf5", ".h5"):
        if not path.is_file():
            raise SeqrlError(f"dataset file {src} does not exist")
        data = load_d4rl_hdf5(path, env_id)
    elif path.suffix == ".parquet":
        if not path.is_file():
            raise SeqrlError(f"dataset file {src} does not exist")
        data = load_parquet(path, env_id)
    elif path.exists():
        raise SeqrlError(f"{src}: not a seqrl dataset directory, .hdf5 or .parquet file")
    else:
        data = _load_by_id(src, env_id)
    validate(data)
    return data


def _load_by_id(src: str, env_id: Optional[str]) -> Episodes:
    try:
        import minari

        local = set(minari.list_local_datasets())
    except Exception:  # minari missing or its data dir unreadable: not a Minari id then
        local = set()
    if src in local:
        return load_minari(src, env_id)
    if looks_like_minari_id(src):
        return download_minari(src, env_id)
    if "/" in src and not src.startswith((".", "/")):
        return load_hub_dataset(src, env_id)
    raise SeqrlError(f"dataset {src!r} not found: not a path, a local Minari dataset or a Hub id")
