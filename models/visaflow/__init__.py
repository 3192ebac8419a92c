"""ViSA-Flow (semantic action flow): grounding masks -> LK point tracks -> amplified frames -> ViT encoder phi.

Public API: ``ViSAFlowConfig``, ``ViSAFlowEncoder`` (``encode``, ``pool``, ``save``, ``load``) and the torch-free
``ViSAFlowPreprocessor`` (``process_video``, streaming ``step``), plus the mask sources in ``grounding``.
"""

from models.visaflow.grounding import SaliencyMaskSource, SamMaskSource, SegmentationMaskSource
from models.visaflow.preprocess import FlowFrame, ViSAFlowPreprocessor
from models.visaflow.tracking import PointTracker, Tracks

__all__ = [
    "SegmentationMaskSource",
    "SaliencyMaskSource",
    "SamMaskSource",
    "ViSAFlowPreprocessor",
    "FlowFrame",
    "PointTracker",
    "Tracks",
]  # + ViSAFlowConfig, ViSAFlowEncoder (lazy: torch)


def __getattr__(name):  # the encoder imports torch: load it only when asked for
    if name in ("ViSAFlowConfig", "ViSAFlowEncoder"):
        from models.visaflow import encoder

        return getattr(encoder, name)
    raise AttributeError(name)
