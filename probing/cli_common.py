"""What the ``probe`` sub-commands share on the command line: the refusal of flags given for a
probe the command does not fit.

A flag counts as given when it is on the command line, whatever its value (``--linear-c 1.0``
too): :func:`track_given` has the tracked flags record their use
(:func:`affprobe.cli_util.record_given`).

Example:
    >>> from affprobe.cli_util import Parser
    >>> from affprobe.config import add_config_arguments
    >>> from probing.config import RouterConfig
    >>> parser = Parser(prog="probe router")
    >>> spec = track_given(parser, add_config_arguments(parser, RouterConfig))
    >>> mlp = ["--layer", "2", "--probe", "mlp"]
    >>> read_config(spec, parser.parse_args([*mlp, "--linear-c", "1"]))   # the default value
    Traceback (most recent call last):
    ...
    ValueError: --linear-c is a setting of the linear probe, which is not fitted (--probe mlp): ...
    >>> read_config(spec, parser.parse_args([*mlp, "--mlp-hidden", "8"])).mlp.hidden
    8
"""

from __future__ import annotations

import argparse
from typing import Any

from affprobe.cli_util import given, record_given
from affprobe.config import ConfigSpec, config_from_arguments

#: The flag prefixes that set one probe only: ``--linear-*`` the linear, ``--mlp-*`` the MLP.
PROBE_PREFIXES = {"linear": "--linear-", "mlp": "--mlp-"}
PROBE_NAMES = {"linear": "linear probe", "mlp": "MLP probe"}
#: The flags that apply only to ``probe router --layer best``.
CHOICE_PREFIX = "--validation-"


def _tracked(flag: str) -> bool:
    return flag.startswith((*PROBE_PREFIXES.values(), CHOICE_PREFIX))


def track_given(parser: argparse.ArgumentParser, spec: ConfigSpec) -> ConfigSpec:
    """Let :func:`read_config` tell which of ``spec``'s probe-specific flags (``--linear-*``,
    ``--mlp-*``, ``--validation-*``) are on the command line
    (:func:`affprobe.cli_util.record_given`); returns ``spec``."""
    record_given(parser, [leaf.dest for leaf in spec.leaves if _tracked(leaf.flag)])
    return spec


def given_flags(spec: ConfigSpec, args: argparse.Namespace) -> list[str]:
    """The tracked flags of ``spec`` given on the command line, in the spec's order."""
    dests = given(args)
    return list(dict.fromkeys(leaf.flag for leaf in spec.leaves
                              if leaf.dest in dests and _tracked(leaf.flag)))


def _probes(config: Any) -> tuple[tuple[str, ...], str, str]:
    """The probes ``config`` fits, the flag that chose them, and how to fit another."""
    if hasattr(config, "probe"):  # a router: one probe
        return (config.probe,), f"--probe {config.probe}", "pass --probe {}"
    sweep = getattr(config, "sweep", config)
    return tuple(sweep.probes), f"--probes {','.join(sweep.probes)}", "add {} to --probes"


def check_given(config: Any, given: list[str]) -> None:
    """Refuse, in one line naming the flag, a flag ``given`` that ``config`` does not use: a
    ``--linear-*`` flag when no linear probe is fitted, an ``--mlp-*`` flag when no MLP is, a
    ``--validation-*`` flag of a router whose ``--layer`` is not ``best``."""
    probes, chosen, fix = _probes(config)
    for probe, prefix in PROBE_PREFIXES.items():
        flags = [flag for flag in given if flag.startswith(prefix)]
        if flags and probe not in probes:
            raise ValueError(f"{flags[0]} is a setting of the {PROBE_NAMES[probe]}, which is not "
                             f"fitted ({chosen}): drop {flags[0]}, or {fix.format(probe)}")
    choice = [flag for flag in given if flag.startswith(CHOICE_PREFIX)]
    if choice and getattr(config, "layer", "best") != "best":
        raise ValueError(f"{choice[0]} applies to --layer best (the layer chosen on validation "
                         f"phrasings), and --layer is {config.layer}: drop {choice[0]}")


def read_config(spec: ConfigSpec, args: argparse.Namespace) -> Any:
    """The config of ``spec`` from the parsed ``args`` (:func:`affprobe.config.
    config_from_arguments`), after refusing the flags it does not use (:func:`check_given`)."""
    given = given_flags(spec, args)
    config = config_from_arguments(spec, args)
    check_given(config, given)
    return config
