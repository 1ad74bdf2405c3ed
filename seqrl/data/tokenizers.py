"""Per-dimension discretization for the Trajectory Transformer: each column gets N bins of its own.

Uniform bins split [min, max] evenly; quantile bins hold equal shares of the data (the TT paper compares
both). Tokens of column j live at offset j * N in one shared vocabulary. Decoding returns the bin's
centre (uniform) or the mean of the fitted data inside the bin (quantile), so a round trip is off by at
most one bin width. Fitted with numpy, applied with torch (on any device, inside a model's forward);
the TT model keeps edges and centres as buffers in its safetensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from seqrl.errors import SeqrlError


@dataclass
class Discretizer:
    edges: torch.Tensor  # [D, N + 1] float64 bin edges per column (increasing)
    centres: torch.Tensor  # [D, N] float64 value each bin decodes to
    kind: str  # "uniform" or "quantile"

    @classmethod
    def fit(cls, data: np.ndarray, num_bins: int = 100, kind: str = "uniform") -> "Discretizer":
        """data: [N, D] (numpy or torch) -> per-column bins."""
        data = np.asarray(torch.as_tensor(data).double().cpu() if torch.is_tensor(data) else data, dtype=np.float64)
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
            tokens = cls(torch.from_numpy(edges), torch.zeros(edges.shape[0], num_bins), kind).encode(data).numpy()
            centres = 0.5 * (edges[:, 1:] + edges[:, :-1])
            for j in range(data.shape[1]):
                counts = np.bincount(tokens[:, j], minlength=num_bins)
                sums = np.bincount(tokens[:, j], weights=data[:, j], minlength=num_bins)
                centres[j] = np.where(counts > 0, sums / np.maximum(counts, 1), centres[j])
        else:
            raise SeqrlError(f"discretization must be uniform or quantile; got {kind!r}")
        return cls(torch.from_numpy(edges), torch.from_numpy(centres), kind)

    def encode(self, x: np.ndarray | torch.Tensor, columns: slice = slice(None)) -> torch.Tensor:
        """[..., d] values of `columns` (default: all D) -> [..., d] int64 bin indices in [0, N)
        (values outside the fitted range clip to the end bins)."""
        inner = self.edges[columns, 1:-1].contiguous()  # [d, N - 1]: bin b holds inner[b - 1] <= x < inner[b]
        x = torch.as_tensor(x, dtype=self.edges.dtype, device=self.edges.device)
        flat = x.reshape(-1, inner.shape[0]).T.contiguous()  # [d, M]
        return torch.searchsorted(inner, flat, right=True).T.reshape(x.shape)

    def decode(self, tokens: np.ndarray | torch.Tensor, columns: slice = slice(None)) -> torch.Tensor:
        """[..., d] bin indices of `columns` (default: all D) -> [..., d] float64 values."""
        tokens = torch.as_tensor(tokens, device=self.centres.device)
        centres = self.centres[columns]  # [d, N]
        cols = torch.arange(centres.shape[0], device=tokens.device).expand(tokens.shape)
        return centres[cols, tokens]
