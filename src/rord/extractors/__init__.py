"""Feature extractors: rord's dense networks, OpenCV SIFT/ORB and the peers, behind one registry.

Every extractor has ``.heads``, ``.timings`` and ``.extract(image) -> {head: Features}``.
"""

from rord.extractors.registry import (
    DEFAULT_MODEL,
    PEERS,
    REGISTRY,
    SPEC_KEYS,
    ModelSpec,
    build_extractor,
    extraction_conf,
    list_models,
    load_model,
    load_peer,
    missing_requirement,
    model_conf,
)

__all__ = [
    "DEFAULT_MODEL",
    "PEERS",
    "REGISTRY",
    "SPEC_KEYS",
    "ModelSpec",
    "build_extractor",
    "extraction_conf",
    "list_models",
    "load_model",
    "load_peer",
    "missing_requirement",
    "model_conf",
]
