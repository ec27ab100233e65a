"""Built-in predictor plugins, installed as ``trajbench.predictors``; importing registers them."""

from . import constant_velocity, dgfnet, lanegcn  # noqa: F401
