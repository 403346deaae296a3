"""rord: rotation-robust local feature matching (RoRD, Parihar et al., IROS 2021).

The public API is imported on first use, so that ``import rord.errors`` (or any light module)
does not load torch.
"""

from __future__ import annotations

import importlib
from typing import Any

# public name → the module that defines it
_API = {
    "RordError": "rord.errors",
    "Features": "rord.types",
    "Matches": "rord.types",
    "read_image": "rord.io.images",
    "write_image": "rord.io.images",
    "DEFAULT_MODEL": "rord.presets",
    "list_presets": "rord.presets",
    "list_models": "rord.presets",
    "Extractor": "rord.api",
    "Matcher": "rord.api",
    "verify": "rord.api",
    "match_pair": "rord.api",
    "match_upright": "rord.pipelines.rotation.frontend",
    "orient_collection": "rord.pipelines.rotation.orient",
    "localize": "rord.pipelines.localize",
    "read_orientation": "rord.io.orientation",
}
__all__ = [*_API, "__version__"]


def __getattr__(name: str) -> Any:
    if name == "__version__":
        from rord.conf import package_version

        globals()[name] = value = package_version()
        return value
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rord' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
