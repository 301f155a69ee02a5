"""``segment``: the segmentation half's command line (a thin layer over the Python API)."""

from __future__ import annotations

from affprobe.cli_util import run_cli

#: Modules that each add sub-commands through ``register(subparsers)``.
COMMAND_MODULES = [
    "segmentation.cli_eval",
    "segmentation.cli_train",
    "segmentation.cli_run",
    "affprobe.cli_data",
]


def main(argv: list[str] | None = None) -> int:
    return run_cli(
        "segment",
        "Segment affordances and surface normals with a decoder over frozen DINOv2.",
        COMMAND_MODULES,
        argv,
    )


if __name__ == "__main__":
    raise SystemExit(main())
