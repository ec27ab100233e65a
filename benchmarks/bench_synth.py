"""Benchmark of the synthetic generator: ``python benchmarks/bench_synth.py --format av2
--scenes 1000 --workers 2`` writes into a temporary folder (or ``--out``) and prints scenes/s.

The target is 1,000 AV2 scenes in under 60 s with 2 workers on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from trajbench.datasets.synthetic import generate


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--format", choices=("av2", "av1"), default="av2")
    parser.add_argument("--scenes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="train")
    parser.add_argument("--out", type=Path, default=None, help="keep the output here")
    args = parser.parse_args(argv)

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        t0 = time.perf_counter()
        report = generate(
            args.format,
            out,
            args.scenes,
            seed=args.seed,
            split=args.split,
            workers=args.workers,
            progress=False,
        )
        seconds = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        print(
            f"{args.format}: {report.scenes_written} scenes written ({report.scenes_skipped} "
            f"skipped) in {seconds:.2f} s with {args.workers} worker(s) on {os.cpu_count()} "
            f"CPU(s): {args.scenes / seconds:.1f} scenes/s, {size / 2**20:.1f} MiB"
        )
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
