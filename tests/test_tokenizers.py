"""The Trajectory Transformer's per-dimension discretizer."""

import numpy as np
import pytest
import torch

from seqrl.data.tokenizers import Discretizer
from seqrl.errors import SeqrlError


def test_uniform_bins_by_hand():
    d = Discretizer.fit(np.array([[0.0, 10.0], [4.0, 20.0]]), num_bins=4, kind="uniform")
    np.testing.assert_allclose(d.edges[0], [0, 1, 2, 3, 4])
    np.testing.assert_allclose(d.centres[1], [11.25, 13.75, 16.25, 18.75])
    assert d.encode(np.array([[0.0, 10.0], [0.99, 12.6], [4.0, 20.0], [9.0, -5.0]])).tolist() == [
        [0, 0], [0, 1], [3, 3], [3, 0]]


@pytest.mark.parametrize("kind", ["uniform", "quantile"])
def test_round_trip_within_one_bin(kind):
    rng = np.random.default_rng(0)
    x = np.stack([rng.normal(size=5000), rng.exponential(size=5000), rng.uniform(-1, 1, 5000)], 1)
    d = Discretizer.fit(x, num_bins=100, kind=kind)
    tokens = d.encode(x)
    back = d.decode(tokens).numpy()
    width = np.take_along_axis(np.diff(d.edges.numpy(), axis=1), tokens.T.numpy(), axis=1).T
    assert (np.abs(back - x) <= width + 1e-9).all()
    assert d.encode(back).tolist() == d.encode(x).tolist()  # decoded values land in their own bin


def test_quantile_bins_hold_equal_mass():
    x = np.random.default_rng(1).exponential(size=(10000, 1))
    d = Discretizer.fit(x, num_bins=10, kind="quantile")
    counts = np.bincount(d.encode(x)[:, 0], minlength=10)
    assert counts.min() >= 950 and counts.max() <= 1050


def test_encode_keeps_leading_shape_and_decodes_column_slices():
    d = Discretizer.fit(np.random.default_rng(4).normal(size=(200, 4)), num_bins=10, kind="uniform")
    x = torch.randn(3, 5, 4)
    tokens = d.encode(x)
    assert tokens.shape == (3, 5, 4) and tokens.dtype == torch.int64
    assert torch.equal(tokens.reshape(-1, 4), d.encode(x.reshape(-1, 4)))
    assert torch.equal(d.decode(tokens[..., 2:], columns=slice(2, None)), d.decode(tokens)[..., 2:])


def test_bad_input():
    with pytest.raises(SeqrlError, match="uniform or quantile"):
        Discretizer.fit(np.zeros((3, 2)), kind="log")
    with pytest.raises(SeqrlError, match="non-empty"):
        Discretizer.fit(np.zeros((0, 2)))
