"""Trajectory-forecasting metrics, exact to the official Argoverse evaluators."""
