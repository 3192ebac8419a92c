"""The ViVLA policy: parallel decoding of latent and robot actions from a demo video (paper Sec. III-B).

Entry points: ``ViVLAConfig`` (config), ``ViVLA`` (the nn.Module), ``compute_losses`` (training objectives),
``ViVLAPolicy`` in ``models.policy.inference`` (what the ROS policy node calls).
"""

from .config import ViVLAConfig
from .model import Decoded, PolicyInputs, PolicyTargets, ViVLA

__all__ = ["ViVLAConfig", "ViVLA", "PolicyInputs", "PolicyTargets", "Decoded"]
