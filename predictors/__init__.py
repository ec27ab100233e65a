"""Built-in predictor plugins, installed as ``trajbench.predictors``."""

from . import (
    constant_velocity,  # noqa: F401  (registers "constant_velocity")
    dgfnet,  # noqa: F401  (registers the dgfnet* predictors)
)
