"""Feature builders: Scene (city frame) to the tensors predictors consume."""
