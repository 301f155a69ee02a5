"""``probe``: the probing half's command line (a thin layer over the Python API)."""

from __future__ import annotations

from affprobe.cli_util import run_cli

#: Modules that each add sub-commands through ``register(subparsers)``.
COMMAND_MODULES = [
    "prompts.cli",
    "probing.cli_extract",
    "probing.cli_sweep",
    "probing.cli_router",
    "probing.cli_causal",
]


def main(argv: list[str] | None = None) -> int:
    return run_cli(
        "probe",
        "Probe a vision-language-action model for the affordance a goal-level instruction needs.",
        COMMAND_MODULES,
        argv,
    )


if __name__ == "__main__":
    raise SystemExit(main())
