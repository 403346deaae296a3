"""``rord reconstruct``: photos to a COLMAP model (``run.reconstruct``; its docstring says
how). ``options`` names the pipelines and their stages, ``state`` keeps a run resumable,
``stages`` runs each stage."""

from rord.pipelines.reconstruct.options import PIPELINES, default_conf, pipeline
from rord.pipelines.reconstruct.run import reconstruct, summary_text

__all__ = ["PIPELINES", "default_conf", "pipeline", "reconstruct", "summary_text"]
