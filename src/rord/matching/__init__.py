"""Matching: mutual nearest neighbours, the correspondence ensemble, geometric verification."""

from rord.matching.ensemble import ENSEMBLE_CONF, ensemble_conf, match_heads
from rord.matching.mnn import cyclic_shift, mutual_nn, mutual_nn_oriented
from rord.matching.verify import VERIFY_CONF, verify
from rord.types import Matches

__all__ = [
    "ENSEMBLE_CONF",
    "VERIFY_CONF",
    "Matches",
    "cyclic_shift",
    "ensemble_conf",
    "match_heads",
    "mutual_nn",
    "mutual_nn_oriented",
    "verify",
]
