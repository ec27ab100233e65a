"""The paper tables as data: table specs (``<name>.toml``) and ``published.toml``.

This folder installs as the package data of ``trajbench.leaderboards`` (read with
`importlib.resources`); generated results (``results/``) are not part of the package.
"""
