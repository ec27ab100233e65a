"""Built-in dataset adapters, installed as ``trajbench.datasets``.

The folder is ``datasets/`` in the source tree but installs under the ``trajbench`` namespace
(see ``[tool.setuptools] package-dir`` in pyproject.toml), so it never collides with the PyPI
package ``datasets``. Importing this package registers the built-in adapters.
"""

from trajbench.datasets import argoverse1, argoverse2, synthetic_source  # noqa: F401  (register)
