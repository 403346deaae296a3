"""The shipped default model (rord-ce-union) on real photos: large rotations recovered end to end."""

import json

import pytest

from rord.cli import main
from rord.extractors.dense import DenseExtractor
from rord.extractors.registry import BUNDLED_WEIGHTS, SFM_WEIGHTS
from rord.extractors.scale_views import ScaleViews
from rord.extractors.views import RotatedViews
from rord.geometry.homography import corner_error
from rord.presets import DEFAULT_MODEL, PRESETS, bundled_file, list_presets, load_model
from tests.cli.test_cli import rotated_pair


def test_default_model_is_the_trained_network():
    assert BUNDLED_WEIGHTS.is_file(), "the package must ship its trained model"
    assert SFM_WEIGHTS.is_file(), "the package must ship the SfM-fine-tuned model"
    assert bundled_file(DEFAULT_MODEL) == SFM_WEIGHTS
    assert DEFAULT_MODEL == "rord-ce-union-sfm"
    ex = load_model(DEFAULT_MODEL, conf={"device": "cpu"})
    # the 90°-equivariant net, run on the image and on a 45° view of it, both also at half size
    assert isinstance(ex, ScaleViews) and isinstance(ex.inner, RotatedViews)
    assert isinstance(ex.base, DenseExtractor) and ex.inner.base is ex.base
    assert ex.heads == [
        "vanilla", "rord", "vanilla@45", "rord@45",
        "vanilla@s2", "rord@s2", "vanilla@45s2", "rord@45s2",
    ]  # fmt: skip
    assert ex.base.group == 4
    plain = load_model("rord-ce", conf={"device": "cpu"})  # the previous default: no scale views
    assert isinstance(plain, RotatedViews) and plain.heads == ex.heads[:4]


@pytest.mark.parametrize("angle", [45, 90, 135, 180])
def test_default_model_recovers_rotations(real_photo, tmp_path, angle):
    a, b, H = rotated_pair(real_photo, angle, tmp_path)
    out = tmp_path / "r.json"
    assert main(["match", str(a), str(b), "--json", str(out)]) == 0  # default model
    res = json.loads(out.read_text())
    assert res["model"] == "rord-ce-union-sfm"
    err = corner_error(
        __import__("numpy").array(res["homography"]), H, real_photo.shape[1], real_photo.shape[0]
    )
    assert err < 3.0, f"{angle}°: corner error {err:.2f} px"
    assert res["num_inliers"] >= 30


# what main's ``match_images`` gave before the preset table (commit 4d56400): v_graffiti 1 → 2
# scaled to a 320 px longer edge, on the CPU; count and a hash of the (idx0, idx1) pairs. The
# hashes matched exactly when the table was merged (bf16, an AVX2 CPU); kernels differ between
# CPUs and precisions (bf16 where native, else fp32), so the test holds the counts to 3 %
PINNED = {
    ("rord-ce-union-sfm", "homography"): (348, 315, "8d317de1b4f9604fcbd7b60b9cf1bd23055a2dbf"),
    ("rord-ce-union-sfm", "none"): (348, 348, "8d317de1b4f9604fcbd7b60b9cf1bd23055a2dbf"),
    ("rord-ce-sfm", "none"): (292, 292, "d70b0ffe7a37297835beb31f581b16e455c6dcf3"),
}
# and ``Matcher`` + ``verify``: the inlier matches of main's Matcher(geometry="homography")
PINNED_API = (348, 315, "2d9acae477ec164f3b65721464b4d5f2d41ce8c9")


def _graffiti_pair():
    import cv2

    from rord.io.images import read_image
    from tests.conftest import HPATCHES

    def small(x):
        s = 320 / max(x.shape[:2])
        size = (round(x.shape[1] * s), round(x.shape[0] * s))
        return cv2.resize(x, size, interpolation=cv2.INTER_AREA)

    g = HPATCHES / "v_graffiti"
    return small(read_image(g / "1.ppm")), small(read_image(g / "2.jpg"))


def test_presets_give_mains_matches():
    """The preset table changed no match: the default and the precise alternative give main's."""
    import hashlib

    import numpy as np

    import rord
    from rord.pipelines.pair import match_images

    def sha(a):
        return hashlib.sha1(np.ascontiguousarray(a, np.int64).tobytes()).hexdigest()

    a, b = _graffiti_pair()
    for (model, geometry), want in PINNED.items():
        m = match_images(a, b, model, geometry=geometry, extract_conf={"device": "cpu"})["matches"]
        assert sha(np.stack([m.idx0, m.idx1], 1)) and _near((len(m), m.num_inliers), want), model
    ex = rord.Extractor(device="cpu")
    f0, f1 = ex.extract(a), ex.extract(b)
    raw = rord.Matcher()({"image0": f0, "image1": f1})
    geo = rord.verify(raw, f0, f1, geometry="homography")
    assert _near((raw["num_matches"], geo["num_inliers"]), PINNED_API)


def _near(got: tuple, want: tuple) -> bool:
    return all(abs(g - w) <= 0.03 * w for g, w in zip(got, want[:2]))


def test_public_presets_are_no_ablations():
    public = [r["name"] for r in list_presets()]
    assert public == list(PRESETS) and public[0] == DEFAULT_MODEL
    assert set(public) == {
        "rord-ce-union-sfm", "rord-ce-sfm", "rord-upright-sfm", "vanilla-compact", "rord-compact",
        "rord-ce-compact",
        "d2net-vgg16", "rord-vgg16", "rord-ce-vgg16", "sift", "orb",
        "aliked-n16", "aliked-n16rot", "disk", "xfeat", "superpoint",
    }  # fmt: skip
    for p in PRESETS.values():  # plain data: the matching rule is the preset's
        assert set(p) == {"description", "extractor", "matcher"} and "rule" in p["matcher"]
