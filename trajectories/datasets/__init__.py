"""Data sets as :class:`trajectories.Scenes`: L-GAP, ETH/UCY, the synthetic gap-acceptance
generator (the built-in default) and held-out splits by group.

Real data is read from ``$TRAJCERT_DATA`` or ``../shared/data`` beside the checkout (never
copied into the repository, never unpickled).
"""

from trajectories.datasets.eth_ucy import (
    ETH_UCY_DT,
    ETH_UCY_EXTRA,
    ETH_UCY_FILES,
    ETH_UCY_SCENES,
    load_eth_ucy,
    scene_files,
)
from trajectories.datasets.lgap import default_data_root, find_data_file, load_lgap
from trajectories.datasets.splits import DATA_NAMES, default_data, split_by_group, train_val_split
from trajectories.datasets.synthetic import GapAcceptanceParams, gap_acceptance, gap_acceptance_statistics

__all__ = [
    "load_lgap",
    "load_eth_ucy",
    "scene_files",
    "gap_acceptance",
    "GapAcceptanceParams",
    "gap_acceptance_statistics",
    "split_by_group",
    "train_val_split",
    "default_data",
    "DATA_NAMES",
    "find_data_file",
    "default_data_root",
    "ETH_UCY_FILES",
    "ETH_UCY_SCENES",
    "ETH_UCY_EXTRA",
    "ETH_UCY_DT",
]
