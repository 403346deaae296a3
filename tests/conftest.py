import os
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.fail(f"test data missing: {p} (../shared/data must sit beside the repo)")
    return p


@pytest.fixture(scope="session")
def real_photo() -> np.ndarray:
    """A real 640×480 photo that is not in the training pool (TUM freiburg3 frame)."""
    from rord.image_io import read_image

    folder = shared_path("freiburg_samples")
    return read_image(sorted(folder.glob("*.png"))[0])
