"""The benchmarks' preset table (``benchmarks/presets.json``: ablations and superseded defaults),
registered for this process and for the processes it starts (``RORD_PRESETS``)."""

from __future__ import annotations

import os
from pathlib import Path

SPEC = Path(__file__).resolve().parent / "presets.json"


def register_benchmark_presets() -> None:
    """Make the ablation names (rord-ce, rord-ce-union, rord-ce-d2, vanilla, rord) nameable here
    and in child processes (Dask workers, ``rord`` subprocesses)."""
    paths = [p for p in os.environ.get("RORD_PRESETS", "").split(os.pathsep) if p]
    if str(SPEC) not in paths:
        os.environ["RORD_PRESETS"] = os.pathsep.join([*paths, str(SPEC)])


register_benchmark_presets()
