"""Model registry: every matcher rord knows, by name, and how it is loaded.

``load_model(name)`` returns an extractor whose ``extract(image)`` gives ``{head: Features}``;
a model with two heads is matched with the correspondence ensemble.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from rord.errors import RordError

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
# the default model (see README: which network it is and how it was trained)
BUNDLED_WEIGHTS = WEIGHTS_DIR / "rord_default.safetensors"
# the paper-faithful compact model: plain CNN, vanilla head + RoRD head on a frozen backbone
COMPACT_WEIGHTS = WEIGHTS_DIR / "rord_compact.safetensors"
DEFAULT_MODEL = "rord-ce"


@dataclass(frozen=True)
class ModelSpec:
    name: str
    description: str
    source: str  # 'bundled' | 'user' | 'opencv'
    heads: tuple[str, ...]
    file: Path | None = None  # bundled weights
    extraction: tuple = ()  # extractor defaults, (key, value) pairs (user options override)

    @property
    def n_weights(self) -> int:
        return len(self.heads) if self.source == "user" else 0


# the default model's extraction: DoG keypoints described by both heads (upright and, for the
# 90°-equivariant net, turned by 45° on a canvas cropped to 80 %)
DOG = (("detector", "dog"), ("view_crop", 0.8))
# how the default model extracted before the DoG detector (D2 maxima, full 45° canvas)
D2_VIEWS = (("detector", "d2"), ("view_crop", 1.0))

REGISTRY: dict[str, ModelSpec] = {
    s.name: s
    for s in [
        ModelSpec(
            "vanilla",
            "default model, vanilla (upright-trained) head",
            "bundled",
            ("vanilla",),
            BUNDLED_WEIGHTS,
            DOG,
        ),
        ModelSpec(
            "rord",
            "default model, rotation-robust head",
            "bundled",
            ("rord",),
            BUNDLED_WEIGHTS,
            DOG,
        ),
        ModelSpec(
            "rord-ce",
            "default model, correspondence ensemble of both heads (consensus rule)",
            "bundled",
            ("vanilla", "rord"),
            BUNDLED_WEIGHTS,
            DOG,
        ),
        ModelSpec(
            "rord-ce-d2",
            "default network with D2 detection (the previous default: feature-map maxima)",
            "bundled",
            ("vanilla", "rord"),
            BUNDLED_WEIGHTS,
            D2_VIEWS,
        ),
        ModelSpec(
            "vanilla-compact",
            "paper-faithful compact CNN, vanilla head",
            "bundled",
            ("vanilla",),
            COMPACT_WEIGHTS,
        ),
        ModelSpec(
            "rord-compact",
            "paper-faithful compact CNN, RoRD head",
            "bundled",
            ("rord",),
            COMPACT_WEIGHTS,
        ),
        ModelSpec(
            "rord-ce-compact",
            "paper-faithful compact CNN, correspondence ensemble",
            "bundled",
            ("vanilla", "rord"),
            COMPACT_WEIGHTS,
        ),
        ModelSpec(
            "d2net-vgg16",
            "D2-Net VGG16, user weights (d2_tf.pth, d2_ots.pth …)",
            "user",
            ("vanilla",),
        ),
        ModelSpec("rord-vgg16", "RoRD VGG16, user weights (rord.pth)", "user", ("rord",)),
        ModelSpec(
            "rord-ce-vgg16",
            "D2-Net + RoRD VGG16 ensemble, --weights D2NET --weights RORD",
            "user",
            ("vanilla", "rord"),
        ),
        ModelSpec("sift", "OpenCV SIFT (RootSIFT descriptors)", "opencv", ("sift",)),
        ModelSpec("orb", "OpenCV ORB", "opencv", ("orb",)),
    ]
}


def _peers() -> dict:
    """Third-party extractors (optional packages), see rord.peers."""
    from rord.peers import PEERS

    return PEERS


def list_models() -> list[dict]:
    rows = []
    for s in REGISTRY.values():
        if s.source == "bundled":
            where = str(s.file) if s.file.is_file() else "not trained yet (falls back to sift)"
        elif s.source == "user":
            where = f"--weights PATH (×{s.n_weights})"
        else:
            where = "built into OpenCV"
        rows.append({"name": s.name, "description": s.description, "weights": where})
    for name, (description, _) in _peers().items():
        rows.append(
            {"name": name, "description": f"peer: {description}", "weights": "see description"}
        )
    return rows


def load_model(
    name: str = DEFAULT_MODEL, weights: list[str] | None = None, conf: dict | None = None
):
    """Build the extractor for a registered model name (see ``rord models``)."""
    from rord.features import DenseExtractor, OpenCVExtractor

    if name not in REGISTRY:
        peers = _peers()
        if name in peers:
            return peers[name][1](conf, weights)
        known = ", ".join([*REGISTRY, *peers])
        raise RordError(f"unknown model '{name}' (known: {known})")
    spec = REGISTRY[name]
    conf = dict(conf or {})
    weights = list(weights or [])
    if spec.source == "opencv":
        if weights:
            raise RordError(f"model '{name}' takes no --weights")
        return OpenCVExtractor(name, conf)
    if spec.source == "bundled":
        path = Path(weights[0]) if weights else spec.file
        if len(weights) > 1:
            raise RordError(f"model '{name}' takes at most one --weights file")
        if not path.is_file() and not weights:
            print(
                f"note: model '{name}' has no trained weights in this install; using sift",
                file=sys.stderr,
            )
            return OpenCVExtractor("sift", {"max_keypoints": conf.get("max_keypoints") or 4096})
        from rord.models.weights import load_model_file

        net, _ = load_model_file(path)
        missing = [h for h in spec.heads if h not in net.heads]
        if missing:
            raise RordError(f"{path} has no head(s) {missing} needed by model '{name}'")
        conf = dict(spec.extraction) | conf
        conf.setdefault("heads", list(spec.heads))
        conf.setdefault("max_keypoints", 2048)
        # 90°-equivariant nets get one extra view turned by 45° unless told otherwise
        views = list(conf.pop("views", [45] if getattr(net, "group", 1) == 4 else []))
        crop = conf.pop("view_crop", 1.0)
        ex = DenseExtractor(net, conf)
        if views:
            from rord.features import RotatedViews

            return RotatedViews(ex, views, crop=crop)
        return ex
    # user-supplied original VGG16 checkpoints
    from rord.models.weights import load_d2net_vgg

    if not weights:
        raise RordError(
            f"model '{name}' needs {spec.n_weights} original checkpoint(s): --weights PATH"
            + (" --weights PATH" if spec.n_weights > 1 else "")
        )
    net, second = load_d2net_vgg(weights, list(spec.heads))
    if second is None:
        return DenseExtractor(net, conf)
    return PairExtractor(
        DenseExtractor(net, conf | {"heads": [spec.heads[0]]}),
        DenseExtractor(second, conf | {"heads": [spec.heads[1]]}),
    )


class PairExtractor:
    """Two full networks run one after the other (checkpoints that share no backbone)."""

    def __init__(self, a, b) -> None:
        self.parts = [a, b]
        self.heads = a.heads + b.heads
        self.timings: dict[str, float] = {}

    def extract(self, image):
        out = {}
        total = 0.0
        for p in self.parts:
            out.update(p.extract(image))
            total += p.timings["extract"]
        self.timings["extract"] = total
        return out
