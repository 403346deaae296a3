"""rord: rotation-robust local feature matching (RoRD, Parihar et al., IROS 2021)."""

from rord.errors import RordError
from rord.features import Features
from rord.models import list_models, load_model

__version__ = "0.1.0"
__all__ = ["Features", "RordError", "list_models", "load_model", "__version__"]
