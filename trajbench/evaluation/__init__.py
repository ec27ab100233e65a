"""Evaluation: the prediction store (`store`), ground truth (`ground_truth`), scoring against it
(`scoring`), K-means ensembles of stores (`ensemble_stores`) and efficiency figures
(`efficiency`)."""
