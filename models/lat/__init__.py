"""Latent action tokenizer (ViVLA III-A): ST-transformer encoder + VQ, pixel decoder, A3C, local-global discriminator.

Public API: ``LATConfig`` (``.tiny()`` / ``.paper()``), ``LatentActionTokenizer`` (``encode``, ``encode_video``,
``decode``, ``save``, ``load``), ``LatentActionBuffer``; ``models.lat.trainer.LATTrainer`` runs one optimisation
step of all losses (batch format documented there).
"""

from models.lat.buffer import LatentActionBuffer
from models.lat.config import LATConfig
from models.lat.model import LatentActionTokenizer

__all__ = ["LATConfig", "LatentActionTokenizer", "LatentActionBuffer"]
