"""Entry point ``vivla train policy --data <dir>`` looks for: the ``vivla datagen`` reader of ``models.dataset``."""

from models.dataset import PolicyDataset, open_policy_dataset  # noqa: F401
