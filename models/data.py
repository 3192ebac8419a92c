"""Entry point ``vivla train lat --data <dir>`` looks for: LAT frame pairs from a ``vivla datagen`` dataset."""

from __future__ import annotations


def open_pair_dataset(path, frame_gap: int = 4, img_size: int | None = None):
    """(I_t, I_{t+H}) agentview pairs of every embodiment (``models.dataset.LATPairDataset``).

    Frames come at the dataset's image size; the LAT resizes them to its ``img_size`` itself.
    """
    from models.dataset import LATPairDataset

    return LATPairDataset(path, gap=frame_gap)
