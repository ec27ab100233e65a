"""Feature cache, preprocessing and padded batches: `cache`, `preprocess`, `batch`."""
