"""Write a benchmark's measured figures into ``docs/benchmarks.md``.

Each benchmark script owns one section of that file, between ``<!-- bench:<key> -->`` and
``<!-- /bench:<key> -->``, and rewrites it with the date, the machine, the exact command and
the figures it measured. Other sections are left as they are.

Usage from a script (the folder of the running script is on ``sys.path``)::

    from record import record
    record("sweep-linear", "Linear sweep vs the LogisticRegression loop", body_markdown)
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

DOCS = Path(__file__).resolve().parents[2] / "docs" / "benchmarks.md"
HEADER = """# Benchmarks

Every section below is written by the script it names, with the date, the machine and the exact
command of the run that produced it; rerunning the command rewrites that section. Ratios compare
against a baseline measured in the same run. Nothing here is typed by hand.
"""


def machine() -> str:
    """One line naming the CPU, cores, memory and any GPU torch sees."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory = ""
    try:
        kib = int(Path("/proc/meminfo").read_text().split()[1])
        memory = f", {kib / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    gpu = "no GPU"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return f"{cpu}, {os.cpu_count()} cores{memory}, {gpu}; Python {platform.python_version()}"


def command_line() -> str:
    """The command that is running, as a user would type it."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(DOCS.parents[1])
    except ValueError:
        pass
    return shlex.join(["python", str(script), *sys.argv[1:]])


def record(key: str, title: str, body: str, *, command: str | None = None,
           path: Path = DOCS) -> Path:
    """Replace (or add) the section ``key`` of ``docs/benchmarks.md`` with ``body``."""
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = (
        f"<!-- bench:{key} -->\n## {title}\n\n"
        f"- Command: `{command or command_line()}`\n- Date: {stamp}\n- Machine: {machine()}\n\n"
        f"{body.strip()}\n<!-- /bench:{key} -->\n"
    )
    text = path.read_text(encoding="utf-8") if path.exists() else HEADER
    pattern = re.compile(rf"<!-- bench:{re.escape(key)} -->.*?<!-- /bench:{re.escape(key)} -->\n",
                         re.DOTALL)
    text = pattern.sub(lambda _: section, text) if pattern.search(text) else (
        text.rstrip("\n") + "\n\n" + section)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    print(f"recorded {key!r} in {path}")
    return path
