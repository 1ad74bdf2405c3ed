"""Reading and writing seqrl's own files (JSON, safetensors, text) with one-line errors naming the file.

Writes are atomic: a temporary file beside the target, then a rename, so a reader sees the old file or
the new one, never half of one; a failed write leaves no temporary file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from seqrl.errors import SeqrlError


def read_json(path: Path) -> Any:
    """The JSON value in `path`; a missing, unreadable or cut-off file is a SeqrlError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SeqrlError(f"{path} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SeqrlError(f"{path} is corrupt (not valid JSON: {e})") from None


def read_json_object(path: Path) -> dict[str, Any]:
    value = read_json(path)
    if not isinstance(value, dict):
        raise SeqrlError(f"{path} is corrupt (a JSON object was expected, got {type(value).__name__})")
    return value


def load_tensors(path: Path) -> dict[str, Any]:
    """The tensors of a safetensors file; a missing, truncated or garbage file is a SeqrlError naming it."""
    from safetensors.torch import load_file

    if not Path(path).is_file():
        raise SeqrlError(f"{path} is missing")
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own SafetensorError (and OSError, ValueError) for bad bytes
        raise SeqrlError(f"{path} is corrupt or truncated (not a safetensors file: "
                         f"{str(e).splitlines()[0] if str(e) else type(e).__name__})") from None


def check_file_target(path: Path) -> None:
    """A one-line error when `path` cannot become a file because a directory is there."""
    if Path(path).is_dir():
        raise SeqrlError(f"cannot write {path}: it is a directory")


def write_atomic(path: Path, data: str | bytes) -> None:
    """Replace `path` with `data` atomically; errors name `path`, and no temporary file is left."""
    path = Path(path)
    check_file_target(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
