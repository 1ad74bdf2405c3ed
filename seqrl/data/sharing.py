"""Datasets in other homes: the Hub layout `seqrl data push` uploads, and Minari datasets.

Hub layout (a dataset repo, or the folder `--dry-run` writes): `data/train-00000-of-00001.parquet`, one row
per episode with seqrl's (Minari's) field names; `seqrl_dataset.json`, the dataset's metadata; and a
README.md dataset card. `load_hub_layout` reads such a folder back to the same episodes.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from seqrl.data.episodes import (
    FIELDS,
    FINAL_OBSERVATION,
    Episodes,
    episode_arrays,
    stack_frames,
    stored_fields,
    validate,
)
from seqrl.data.scores import normalized_score
from seqrl.envs import make_env
from seqrl.errors import SeqrlError
from seqrl.files import read_json_object

HUB_METADATA = "seqrl_dataset.json"
HUB_DATA = "data/train-00000-of-00001.parquet"


def episode_table(data: Episodes) -> Any:
    """One Parquet row per episode; per-step arrays as (nested) lists, built from flat numpy buffers."""
    import pyarrow as pa

    def rows(flat: np.ndarray) -> Any:
        """[N, *shape] -> N rows of nested fixed-size lists."""
        values = pa.array(flat.reshape(-1))
        for dim in reversed(flat.shape[1:]):
            values = pa.FixedSizeListArray.from_arrays(values, dim)
        return values

    def column(arrays: list[np.ndarray]) -> Any:
        offsets = np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int32)
        return pa.ListArray.from_arrays(pa.array(offsets), rows(np.concatenate(arrays)))

    names = stored_fields(list(data.episodes[0]))
    return pa.table({k: column([np.asarray(e[k]) for e in data.episodes]) if k != FINAL_OBSERVATION
                     else rows(np.stack([e[k] for e in data.episodes])) for k in names})


def hub_layout_files(data: Episodes, repo_id: str) -> dict[str, bytes]:
    """The files of a Hub dataset repo holding `data`: path in the repo -> bytes."""
    import pyarrow.parquet as pq

    validate(data)
    buffer = io.BytesIO()
    pq.write_table(episode_table(data), buffer)
    metadata = {**data.metadata, "format": "seqrl-hub"}
    return {HUB_DATA: buffer.getvalue(), HUB_METADATA: json.dumps(metadata, indent=2).encode(),
            "README.md": dataset_card(data, repo_id).encode()}


def is_hub_layout(path: Path) -> bool:
    return (path / HUB_METADATA).is_file() and (path / HUB_DATA).is_file()


def load_hub_layout(path: Path, source: str) -> Episodes:
    """Episodes from a folder in the Hub layout (a downloaded snapshot or a dry run)."""
    import pyarrow.parquet as pq

    metadata = read_json_object(path / HUB_METADATA)
    try:
        table = pq.read_table(str(path / HUB_DATA))
    except Exception as e:  # pyarrow raises several types for unreadable files
        raise SeqrlError(f"cannot read {path / HUB_DATA} as Parquet: {e}") from None
    missing = [k for k in FIELDS if k not in table.column_names]
    if missing:
        raise SeqrlError(f"{path / HUB_DATA}: missing column(s) {', '.join(missing)}")
    rows = table.to_pydict()
    names = stored_fields(table.column_names)
    episodes = [episode_arrays({k: rows[k][i] for k in names}) for i in range(table.num_rows)]
    return Episodes(episodes, {**metadata, "source": source})


def dataset_card(data: Episodes, repo_id: str) -> str:
    """README.md of a dataset repo: YAML (task, tags, the Parquet config) and the dataset's summary."""
    from huggingface_hub import DatasetCard, DatasetCardData

    md, s = data.metadata, data.summary()
    env_id = md.get("env_id") or "unknown"
    card_data = DatasetCardData(task_categories=["reinforcement-learning"], license="apache-2.0",
                                tags=["offline-reinforcement-learning", "seqrl", env_id],
                                configs=[{"config_name": "default", "data_files": [{"split": "train",
                                                                                    "path": HUB_DATA}]}])
    refs = (md.get("ref_min_return"), md.get("ref_max_return"))
    ref_text = (f"Normalized scores use the reference returns {refs[0]:g} (random) and {refs[1]:g} (expert): "
                f"this data's mean is {normalized_score(s['return_mean'], *refs):.1f}." if None not in refs else
                "No reference returns are known for this env.")
    body = [f"# {repo_id}", "",
            f"Offline RL episodes of `{env_id}` in seqrl's schema (Minari's field names: "
            f"`{', '.join(FIELDS)}`, one row per episode), collected by: {md.get('source', 'unknown')}.", "",
            "| episodes | transitions | return min | return mean | return max |", "|---|---|---|---|---|",
            f"| {s['episodes']} | {s['transitions']} | {s['return_min']:.2f} | {s['return_mean']:.2f} | "
            f"{s['return_max']:.2f} |", "", ref_text, "",
            "```bash", f"seqrl train --dataset {repo_id} --out models/run", "```", ""]
    return str(DatasetCard(f"---\n{card_data.to_yaml()}\n---\n\n" + "\n".join(body)))


def export_minari(data: Episodes, dataset_id: str) -> Any:
    """Write `data` as a local Minari dataset (Minari's T+1 observations from each episode's final
    observation, never invented); -> the MinariDataset."""
    import minari
    from minari.data_collector import EpisodeBuffer

    validate(data)
    if not data.has_final_observations:
        raise SeqrlError("Minari stores T+1 observations per episode, and this dataset has no final observation "
                         "(collect it with seqrl, or import a D4RL file with next_observations, or a Minari dataset)")
    if data.has_goals:
        raise SeqrlError("export of goal-conditioned datasets to Minari is not supported (dict observations)")
    env_id = data.metadata.get("env_id")
    if not env_id:
        raise SeqrlError("Minari needs the dataset's env id; this dataset does not record one")
    if dataset_id in set(minari.list_local_datasets()):
        raise SeqrlError(f"Minari dataset {dataset_id!r} already exists locally; choose another --dataset-id")
    stack = int(data.metadata.get("frame_stack", 1))  # Minari keeps observations as the env gives them: stacks
    buffers = [EpisodeBuffer(observations=stack_frames(np.concatenate([e["observations"], e[FINAL_OBSERVATION][None]]),
                                                       stack),
                             actions=np.asarray(e["actions"]), rewards=np.asarray(e["rewards"], np.float64),
                             terminations=np.asarray(e["terminations"]), truncations=np.asarray(e["truncations"]))
               for e in data.episodes]
    refs = {"ref_min_score": data.metadata["ref_min_return"], "ref_max_score": data.metadata["ref_max_return"]} if (
        data.metadata.get("ref_min_return") is not None) else {}
    env = make_env(env_id, data.metadata.get("env_kwargs", {}))  # seqrl's own envs registered too
    try:
        return minari.create_dataset_from_buffers(dataset_id, buffers, env=env.spec, algorithm_name="seqrl",
                                                  description=str(data.metadata.get("source", "")), **refs)
    except ValueError as e:  # a malformed id or spaces minari refuses
        raise SeqrlError(f"Minari refused dataset {dataset_id!r}: {e}") from None
    finally:
        env.close()
