"""Per-dimension discretization for the Trajectory Transformer: each column gets N bins of its own.

Uniform bins split [min, max] evenly; quantile bins hold equal shares of the data (the TT paper compares
both). Tokens of column j live at offset j * N in one shared vocabulary. Decoding returns the bin's
centre (uniform) or the mean of the fitted data inside the bin (quantile), so a round trip is off by at
most one bin width. Saved as JSON: no pickle.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqrl.errors import SeqrlError


@dataclass
class Discretizer:
    edges: np.ndarray  # [D, N + 1] bin edges per column (increasing)
    centres: np.ndarray  # [D, N] value each bin decodes to
    kind: str  # "uniform" or "quantile"

    @property
    def num_bins(self) -> int:
        return self.centres.shape[1]

    @property
    def num_columns(self) -> int:
        return self.centres.shape[0]

    @property
    def vocab_size(self) -> int:
        return self.num_columns * self.num_bins

    @classmethod
    def fit(cls, data: np.ndarray, num_bins: int = 100, kind: str = "uniform") -> "Discretizer":
        """data: [N, D] -> per-column bins."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or len(data) == 0:
            raise SeqrlError(f"discretizer needs a non-empty [N, D] array; got shape {data.shape}")
        if num_bins < 1:
            raise SeqrlError(f"num_bins must be >= 1; got {num_bins}")
        if kind == "uniform":
            lo, hi = data.min(0), data.max(0)
            hi = np.where(hi > lo, hi, lo + 1e-6)
            edges = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, num_bins + 1)[None]
            centres = 0.5 * (edges[:, 1:] + edges[:, :-1])
        elif kind == "quantile":
            edges = np.quantile(data, np.linspace(0, 1, num_bins + 1), axis=0).T
            edges = np.maximum.accumulate(edges + np.arange(num_bins + 1) * 1e-9, axis=1)  # strictly increasing
            tokens = cls._bin(data, edges)
            centres = 0.5 * (edges[:, 1:] + edges[:, :-1])
            for j in range(data.shape[1]):
                counts = np.bincount(tokens[:, j], minlength=num_bins)
                sums = np.bincount(tokens[:, j], weights=data[:, j], minlength=num_bins)
                centres[j] = np.where(counts > 0, sums / np.maximum(counts, 1), centres[j])
        else:
            raise SeqrlError(f"discretization must be uniform or quantile; got {kind!r}")
        return cls(edges, centres, kind)

    @staticmethod
    def _bin(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
        n = edges.shape[1] - 1
        out = np.empty(x.shape, dtype=np.int64)
        for j in range(x.shape[1]):
            out[:, j] = np.clip(np.searchsorted(edges[j], x[:, j], side="right") - 1, 0, n - 1)
        return out

    def encode(self, x: np.ndarray) -> np.ndarray:
        """[N, D] values -> [N, D] bin indices in [0, N) (values outside the fitted range clip)."""
        return self._bin(np.asarray(x, dtype=np.float64).reshape(-1, self.num_columns), self.edges)

    def decode(self, tokens: np.ndarray) -> np.ndarray:
        """[N, D] bin indices -> [N, D] values."""
        tokens = np.asarray(tokens)
        return self.centres[np.arange(self.num_columns)[None], tokens]

    def offsets(self) -> np.ndarray:
        """[D] vocabulary offset of each column: column j's bin b is token j * N + b."""
        return np.arange(self.num_columns) * self.num_bins

    def to_dict(self) -> dict:
        return {"kind": self.kind, "edges": self.edges.tolist(), "centres": self.centres.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Discretizer":
        return cls(np.asarray(d["edges"]), np.asarray(d["centres"]), d["kind"])

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> "Discretizer":
        return cls.from_dict(json.loads(Path(path).read_text()))
