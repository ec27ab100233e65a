"""trajbench: benchmark suite for multi-agent trajectory predictors."""

__version__ = "0.1.0"
