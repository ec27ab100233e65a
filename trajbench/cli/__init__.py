"""The ``trajbench`` command: argv → typed requests and calls, nothing else.

Each command group lives in its own module (`data`, `train`, `evaluate`, `experiments`,
`submit`, `plot`, `closed_loop`, `template`), each with ``register(subparsers)``; shared
argument handling is in `options`, request ↔ argv rendering in `requests`. No module outside
this package imports it. Run ``trajbench --help`` or ``trajbench COMMAND --help``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from trajbench.adapter import DatasetConfigError

#: the command modules, in the order their commands are listed by ``--help``
COMMAND_MODULES: tuple[str, ...] = tuple(
    f"trajbench.cli.{name}" for name in ("data", "train", "evaluate", "experiments", "submit",
                                         "plot", "closed_loop", "template", "stats"))

EPILOG = """\
typical session:
  trajbench list                                    what predictors and datasets exist
  trajbench data synth --format av2 --out data/synth --scenes 200 --seed 0
  trajbench preprocess --dataset synthetic --root data/synth --split train --out cache
  trajbench inspect data/synth/train/<id>/scenario_<id>.parquet
  trajbench quickstart                              all of the above on a small default
  trajbench import-checkpoint CKPT --out dgfnet.pt  an authors' DGFNet checkpoint, for trajbench

datasets: av2 (ROOT/<split>/<id>/scenario_<id>.parquet + map JSON), av1 (ROOT/<split>/data/*.csv,
maps with --map-dir), synthetic (output of `trajbench data synth`, either format).
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trajbench", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Benchmark suite for multi-agent trajectory predictors (DGFNet and "
                    "baselines) on Argoverse 1, Argoverse 2 and synthetic data.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # e.g. `trajbench list | head`: the reader left, not an error
        _silence_stdout()
        return 0
    except (OSError, KeyError, ValueError, DatasetConfigError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the checkpoints and shards written so far are whole
        print("\ninterrupted; rerun the same command to resume", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush cannot fail again."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


if __name__ == "__main__":
    sys.exit(main())
