"""Time the test suite and its fast tier, and record both in docs/benchmarks.md.

Usage: ``python tests/benchmarks/bench_tests.py [--skip-full]``. Each tier runs in its own
``python -m pytest -q`` process from the repository root with ``HF_HUB_OFFLINE=1`` and a fresh
``AFFPROBE_CACHE`` (so first-use builds are included, as on a fresh machine).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from record import record

ROOT = Path(__file__).resolve().parents[2]
#: The arguments `make test` adds (two xdist workers, one test file per worker).
MAKE_TEST = ["-n", "2", "--dist", "loadfile"]


def run_tier(args: list[str]) -> tuple[float, str]:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "AFFPROBE_CACHE": cache}
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               *args], cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    summary = next((line for line in reversed(lines) if re.search(r"passed|failed", line)), "?")
    if done.returncode != 0:
        print(done.stdout[-4000:], done.stderr[-2000:], file=sys.stderr)
        raise SystemExit(f"pytest {' '.join(args)} failed: {summary}")
    return wall, summary.strip("= ")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-full", action="store_true", help="time only the fast tier")
    args = parser.parse_args()
    rows = []
    fast, fast_summary = run_tier(["-m", "not slow"])
    rows.append(f"| fast tier: `python -m pytest -q -m \"not slow\"` | {fast:.0f} s | "
                f"{fast_summary} |")
    if not args.skip_full:
        full, full_summary = run_tier(MAKE_TEST)
        rows.append(f"| whole suite: `make test` (`python -m pytest -q {' '.join(MAKE_TEST)}`) | "
                    f"{full:.0f} s | "
                    f"{full_summary} |")
    body = "\n".join(["| tier | wall time | pytest's summary |", "|---|---:|---|", *rows])
    record("tests", "Test suite", body)


if __name__ == "__main__":
    main()
