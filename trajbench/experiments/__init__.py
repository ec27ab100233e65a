"""Paper tables as experiments: specs (`specs`), table kinds (`kinds`), running them
(`reproduce`, `launchers`), writing them (`tables`) and comparisons (`compare`)."""
