import numpy as np
import pytest
import torch

from rord.extractors.dense import DenseExtractor
from rord.extractors.detection import hard_detection, refine, sample_descriptors
from rord.nets.compact import CompactNet


def gaussian_map(h, w, ci, cj, sigma=1.2, channels=8, channel=3):
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    g = np.exp(-((ii - ci) ** 2 + (jj - cj) ** 2) / (2 * sigma**2))
    f = np.zeros((h, w, channels), np.float32)
    f[:, :, channel] = g
    f[:, :, 0] = 0.01  # weak constant channel: never the maximum near the peak
    return torch.from_numpy(f)


@pytest.mark.parametrize("ci,cj", [(10.3, 12.8), (7.0, 7.0), (15.45, 9.6)])
def test_single_peak_gives_one_subpixel_keypoint(ci, cj):
    fmap = gaussian_map(24, 28, ci, cj)
    mask = hard_detection(fmap)
    ij = mask.nonzero()
    assert len(ij) == 1
    pos, keep = refine(fmap, ij)
    assert bool(keep[0])
    # one Newton step on a Gaussian is not exact, but well within 0.1 cell near the peak
    assert abs(float(pos[0, 0]) - ci) < 0.1 and abs(float(pos[0, 1]) - cj) < 0.1


def test_edge_ridge_gives_no_keypoint():
    h, w = 24, 28
    jj = np.arange(w)
    f = np.zeros((h, w, 4), np.float32)
    # a ridge along i with a tiny bump: a local max exists but it is edge-like
    ridge = (
        np.exp(-((jj - 13.0) ** 2) / 2.0)[None, :]
        * (1 + 0.01 * np.exp(-((np.arange(h) - 12.0) ** 2) / 50.0))[:, None]
    )
    f[:, :, 1] = ridge
    mask = hard_detection(torch.from_numpy(f))
    assert int(mask.sum()) == 0


def test_zero_map_gives_nothing():
    assert int(hard_detection(torch.zeros(10, 10, 16)).sum()) == 0


def test_descriptors_are_bilinear_and_normalised():
    f = torch.zeros(4, 4, 2)
    f[1, 1] = torch.tensor([1.0, 0.0])
    f[1, 2] = torch.tensor([0.0, 1.0])
    d = sample_descriptors(f, torch.tensor([[1.0, 1.5]]))
    assert torch.allclose(d, torch.tensor([[2**-0.5, 2**-0.5]]), atol=1e-6)


def test_extractor_maps_cells_to_pixels():
    """A synthetic network output with one peak lands at stride·pos + offset in image pixels."""

    class Peak(CompactNet):
        def forward(self, x, heads=None):
            h, w = x.shape[2] // 4, x.shape[3] // 4
            f = gaussian_map(h, w, 10.25, 20.4, channels=16).permute(2, 0, 1)[None]
            return {n: f for n in (heads or self.head_names)}

    ex = DenseExtractor(Peak(heads=("vanilla",)), {"device": "cpu", "precision": "fp32"})
    out = ex.extract(np.zeros((120, 160, 3), np.uint8))["vanilla"]
    assert len(out) == 1
    np.testing.assert_allclose(out.keypoints[0, :2], [20.4 * 4, 10.25 * 4], atol=0.4)
