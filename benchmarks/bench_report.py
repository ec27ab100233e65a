"""fp32 vs bf16 medians of a ``test_bench_predictors.py`` run, as one Markdown table.

Usage: ``python benchmarks/bench_report.py BENCH.json`` (the file of ``--benchmark-json``, or one
saved under ``.benchmarks/`` by ``--benchmark-save``). One row per predictor and step: the
median of each precision in milliseconds and their ratio ``bf16 / fp32`` (below 1: bf16 is
faster); then the hardware the run states (``machine_info["trajbench"]``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tabulate import tabulate

STEPS = ("forward_b1", "train_step_b16")


def rows(data: dict) -> list[dict]:
    medians: dict[tuple[str, str], dict[str, float]] = {}
    for bench in data["benchmarks"]:
        info = bench["extra_info"]
        key = (info["predictor"], info["step"])
        medians.setdefault(key, {})[info["precision"]] = bench["stats"]["median"]
    out = []
    for (name, step), by_prec in sorted(medians.items(), key=lambda kv: (
            STEPS.index(kv[0][1]) if kv[0][1] in STEPS else len(STEPS), kv[0][0])):
        fp32, bf16 = by_prec.get("fp32"), by_prec.get("bf16")
        out.append(
            {
                "step": step,
                "predictor": name,
                "fp32 median (ms)": None if fp32 is None else 1000 * fp32,
                "bf16 median (ms)": None if bf16 is None else 1000 * bf16,
                "bf16 / fp32": None if fp32 is None or bf16 is None else bf16 / fp32,
            }
        )
    return out


def hardware_line(data: dict) -> str:
    hw = data.get("machine_info", {}).get("trajbench")
    if not hw:
        return "hardware: not recorded"
    flags = " ".join(f for f, on in hw["cpu_flags"].items() if on) or "none"
    return (f"{hw['cpu_model']}, torch {hw['torch']} (CPU capability "
            f"{hw['torch_cpu_capability']}), flags {flags}, {hw['threads']} threads")


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", type=Path, help="a pytest-benchmark JSON file")
    args = parser.parse_args(argv)
    data = json.loads(args.json.read_text())
    table = tabulate(rows(data), headers="keys", tablefmt="github", floatfmt=".2f",
                     missingval="skipped")
    text = f"{table}\n\n{hardware_line(data)}"
    print(text)
    return text


if __name__ == "__main__":
    main()
