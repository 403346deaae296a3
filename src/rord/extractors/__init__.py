"""Feature extractors: rord's dense networks, OpenCV SIFT/ORB and the peers, built from an
extractor conf (``build_extractor``; which conf a name stands for: ``rord.presets``).

Every extractor has ``.heads``, ``.timings`` and ``.extract(image) -> {head: Features}``.
"""

from rord.extractors.registry import (
    NETWORKS,
    PEERS,
    SCHEMAS,
    build_extractor,
    load_peer,
    peer_requirement,
)

__all__ = ["NETWORKS", "PEERS", "SCHEMAS", "build_extractor", "load_peer", "peer_requirement"]
