"""Run the command and Python examples of README.md (or other pages) as a reader would.

Run it in a clone after ``make demo``: every fenced ``bash`` and ``python`` block runs in order
from the clone's root, with ``.venv/bin`` first on ``PATH``; the quick start and the install
blocks (``make ...``, ``python3 -m venv``) are left out, since they made the clone's state.
Stops at the first example that fails and exits 1, naming its page and line.

    .venv/bin/python tests/examples/check_examples.py README.md
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

FENCE = re.compile(r"^```(bash|python)\n(.*?)^```", re.M | re.S)
SETUP = ("make demo", "python3 -m venv")


def examples(page: Path) -> list[tuple[int, str, str]]:
    """``(line, language, code)`` of every runnable block of ``page``."""
    text = page.read_text()
    found = []
    for match in FENCE.finditer(text):
        code = match.group(2)
        if not any(word in code for word in SETUP):
            found.append((text.count("\n", 0, match.start()) + 1, match.group(1), code))
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pages", nargs="+", type=Path, help="Markdown pages (README.md, ...)")
    args = parser.parse_args(argv)
    root = Path.cwd()
    env = {**os.environ, "PATH": f"{root / '.venv' / 'bin'}{os.pathsep}{os.environ['PATH']}",
           "HF_HUB_OFFLINE": "1"}
    python = str(root / ".venv" / "bin" / "python")
    for page in args.pages:
        for line, language, code in examples(page):
            command = ["bash", "-euo", "pipefail", "-c", code] if language == "bash" else [
                python, "-c", code]
            start = time.monotonic()
            done = subprocess.run(command, cwd=root, env=env)
            took = time.monotonic() - start
            if done.returncode != 0:
                print(f"{page}:{line}: the {language} example failed (exit {done.returncode})",
                      file=sys.stderr)
                return 1
            print(f"{page}:{line}: {language} example ran ({took:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
