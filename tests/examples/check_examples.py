"""Run the command and Python examples of README.md (or other pages) as a reader would.

Run it in a clone after ``make demo``: every fenced ``bash`` and ``python`` block runs in order
from the clone's root, with ``.venv/bin`` first on ``PATH``; a page's ``python`` blocks share
one interpreter, as in a notebook (a later block may use an earlier one's names). The quick
start and the install blocks (those starting ``make`` or ``python3 -m venv``) are left out,
since they made the clone's state; ``text`` blocks (synopses, the paper's runs) are not
examples. Stops at the first example that fails and exits 1, naming its page and line.

    .venv/bin/python tests/examples/check_examples.py README.md docs/act.md
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

FENCE = re.compile(r"^```(bash|python)\n(.*?)^```", re.M | re.S)
SETUP = ("make ", "python3 -m venv")


def examples(page: Path) -> list[tuple[int, str, str]]:
    """``(line, language, code)`` of every runnable block of ``page``."""
    text = page.read_text()
    found = []
    for match in FENCE.finditer(text):
        code = match.group(2)
        if not code.lstrip().startswith(SETUP):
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
        session = None
        try:
            for line, language, code in examples(page):
                start = time.monotonic()
                if language == "bash":
                    ok = subprocess.run(["bash", "-euo", "pipefail", "-c", code], cwd=root,
                                        env=env).returncode == 0
                else:
                    session = session or subprocess.Popen(
                        [python, "-u", "-c", DRIVER], cwd=root, env=env, text=True,
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE)
                    session.stdin.write(json.dumps([f"{page}:{line}", code]) + "\n")
                    session.stdin.flush()
                    ok = session.stdout.readline().strip() == "ok"
                if not ok:
                    print(f"{page}:{line}: the {language} example failed", file=sys.stderr)
                    return 1
                print(f"{page}:{line}: {language} example ran ({time.monotonic() - start:.0f} s)")
        finally:
            if session is not None:
                session.stdin.close()
                session.wait()
    return 0


#: One page's Python session: runs each block it is sent in one namespace, answers ok or failed.
DRIVER = """
import json, sys, traceback
names = {"__name__": "__main__"}
for message in sys.stdin:
    where, code = json.loads(message)
    real = sys.stdout
    sys.stdout = sys.stderr  # the block's prints go to stderr; stdout carries the answers
    try:
        exec(compile(code, where, "exec"), names)
        answer = "ok"
    except Exception:
        traceback.print_exc()
        answer = "failed"
    finally:
        sys.stdout = real
    print(answer, flush=True)
"""


if __name__ == "__main__":
    raise SystemExit(main())
