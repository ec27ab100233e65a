"""Arguments every command shares: ``KEY=VALUE`` parsing and rendering, dataset / store / run
arguments.

``--set`` and ``--option`` values are JSON where they parse as JSON (numbers, ``true`` /
``false``, ``null``, lists) and plain strings otherwise; `format_value` is the exact inverse, so
a request rendered to argv parses back to the same values (``"true"`` the string is written as
``"\\"true\\""``, the boolean as ``true``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


class UsageError(ValueError):
    """A bad command-line value (the message names the option); the CLI prints one line."""


def parse_value(text: str) -> Any:
    """A ``--set`` / ``--option`` value: JSON when it parses as JSON, else the string itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def format_value(value: Any) -> str:
    """The inverse of `parse_value`: ``parse_value(format_value(v)) == v`` for JSON-able `v`
    (tuples come back as lists)."""
    if isinstance(value, str) and parse_value(value) == value:
        return value
    if isinstance(value, Path):
        return format_value(str(value))
    return json.dumps(value, allow_nan=False)


def parse_assignments(pairs: Iterable[str], flag: str = "--set") -> dict[str, Any]:
    """``KEY=VALUE`` pairs → dict (`parse_value` values). Keys and value types are checked
    against the receiving dataclass by `trajbench.config_fields.check_fields`."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"{flag}: expected KEY=VALUE, got {pair!r}")
        out[key] = parse_value(value)
    return out


def format_assignments(flag: str, mapping: Mapping[str, Any]) -> list[str]:
    """``[flag, "k=v", flag, ...]`` for `mapping` (the inverse of `parse_assignments`)."""
    return [a for k, v in mapping.items() for a in (flag, f"{k}={format_value(v)}")]


def parse_floats(text: str | None) -> tuple[float, ...] | None:
    """``"0,5,35"`` → ``(0.0, 5.0, 35.0)`` (None stays None)."""
    if text is None:
        return None
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"expected comma-separated numbers, got {text!r}") from None


def format_floats(values: Sequence[float]) -> str:
    """The inverse of `parse_floats` (``repr`` keeps every bit of a float)."""
    return ",".join(repr(float(v)) for v in values)


def store_path(path: str | Path) -> Path:
    """``path`` itself, or ``path/predictions.parquet`` for a folder (an ``eval --out``)."""
    p = Path(path)
    return p / "predictions.parquet" if p.is_dir() or not p.suffix else p


def add_dataset_arguments(p: argparse.ArgumentParser, *, required: bool = True,
                          root_help: str = "dataset root (contains the split folders)") -> None:
    """``--dataset``, ``--root`` and repeated ``--option KEY=VALUE``."""
    p.add_argument("--dataset", required=required,
                   help="registry name: av2, av1, synthetic, ...")
    p.add_argument("--root", required=required, help=root_help)
    add_option_argument(p)


def add_option_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset adapter option, e.g. --option map_dir=DIR (AV1 maps), "
                        "--option map_radius=100")


def add_set_argument(p: argparse.ArgumentParser, what: str = "predictor config") -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"{what} override, e.g. --set dropout=0 (JSON values)")


def adapter_options(args: argparse.Namespace) -> dict[str, Any]:
    """The adapter options of a command: ``--option`` pairs, plus the deprecated ``--map-dir``
    alias of ``--option map_dir=DIR`` where a command still offers it."""
    options = parse_assignments(args.option, "--option")
    map_dir = getattr(args, "map_dir", None)
    if map_dir:
        if "map_dir" in options and options["map_dir"] != map_dir:
            raise UsageError(f"--map-dir {map_dir} and --option map_dir={options['map_dir']} "
                             "disagree; give --option map_dir=DIR only")
        print("note: --map-dir is deprecated; use --option map_dir=DIR (as every command "
              "takes it)", file=sys.stderr)
        options["map_dir"] = map_dir
    return options


def optional_path(value: str | None) -> Path | None:
    return None if value is None else Path(value)
