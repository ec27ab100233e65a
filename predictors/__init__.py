"""Built-in predictor plugins, installed as ``trajbench.predictors``."""
