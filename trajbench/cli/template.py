"""``trajbench new-predictor``: write a predictor plugin package to start from."""

from __future__ import annotations

import argparse


def cmd_new_predictor(args: argparse.Namespace) -> int:
    from trajbench.plugin_template import write_template

    written = write_template(args.name, args.out, force=args.force)
    for path in written:
        print(f"wrote {path}")
    print(f"next: pip install -e {args.out} && trajbench list && pytest {args.out}/tests")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``new-predictor`` to the ``trajbench`` parser."""
    p = sub.add_parser("new-predictor", help="write a predictor plugin package to start from",
                       description="Writes DIR/pyproject.toml (with the trajbench.predictors "
                                   "entry point), DIR/NAME/__init__.py (config, model, loss), "
                                   "DIR/tests/test_NAME.py and DIR/README.md.")
    p.add_argument("name", help="registry name of the new predictor (e.g. my_predictor)")
    p.add_argument("--out", required=True, help="folder to write the package into")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=cmd_new_predictor)
