"""The CMSNet model zoo."""

from .cmsnet import ARRANGEMENTS, ArrangementConfig, CMSNet, arrangement, build
from .counting import count_macs, count_params, count_params_keras, layer_table

__all__ = [
    "ARRANGEMENTS",
    "ArrangementConfig",
    "CMSNet",
    "arrangement",
    "build",
    "count_macs",
    "count_params",
    "count_params_keras",
    "layer_table",
]
