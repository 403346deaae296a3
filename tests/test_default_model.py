"""The shipped default model (rord-ce-union) on real photos: large rotations recovered end to end."""

import json

import pytest

from rord.cli import main
from rord.extractors.dense import DenseExtractor
from rord.extractors.registry import (
    BUNDLED_WEIGHTS,
    DEFAULT_MODEL,
    SFM_WEIGHTS,
    get_spec,
    load_model,
)
from rord.extractors.scale_views import ScaleViews
from rord.extractors.views import RotatedViews
from rord.geometry.homography import corner_error

from .test_cli import rotated_pair


def test_default_model_is_the_trained_network():
    assert BUNDLED_WEIGHTS.is_file(), "the package must ship its trained model"
    assert SFM_WEIGHTS.is_file(), "the package must ship the SfM-fine-tuned model"
    assert get_spec(DEFAULT_MODEL).file == SFM_WEIGHTS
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
