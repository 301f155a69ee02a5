"""Dataclass configs as the one source of every default, and the CLI flags generated from them.

A config field declares its flag through :func:`option` (help text, metavar, choices, a parser
for the command-line string). :func:`add_config_arguments` turns a config (a class or an
instance, whose values become the defaults) into ``argparse`` flags, nested configs included,
and :func:`config_from_arguments` builds the config back from the parsed namespace. Two leaves
that map to the same flag (``--device`` of the extraction and of the sweep inside a run config)
share it when their defaults agree.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Demo:
    ...     seeds: tuple[int, ...] = option((41, 42), help="one split per seed")
    ...     resume: bool = option(True, help="continue a partial run")
    >>> parser = argparse.ArgumentParser()
    >>> spec = add_config_arguments(parser, Demo)
    >>> config_from_arguments(spec, parser.parse_args(["--seeds", "1,2,3", "--no-resume"]))
    Demo(seeds=(1, 2, 3), resume=False)
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from affprobe.device import DTYPES, check_device

_MISSING = dataclasses.MISSING


def option(
    default: Any = _MISSING,
    *,
    help: str,
    metavar: str | None = None,
    choices: Sequence[Any] | None = None,
    parse: Callable[[str], Any] | None = None,
    flag: str | None = None,
    cli: bool = True,
    required: bool = False,
    default_factory: Callable[[], Any] | None = None,
    interval: str | None = None,
) -> Any:
    """A dataclass field that carries its command-line flag.

    Args:
        default: the default value (the single source: flags and functions read it here).
        help: the flag's help text.
        metavar, choices: as in ``argparse``.
        parse: turns the command-line string into the field's value (inferred from the type
            for ``str``, ``int``, ``float``, optional ones and tuples of ``str``/``int``).
        flag: the flag name when it is not ``--<field-name-with-dashes>``.
        cli: False keeps the field off the command line (set from Python only).
        required: the flag must be given.
        default_factory: for a nested config field.
        interval: the range a number (or each number of a tuple) must lie in, written as in
            mathematics: ``"(0, 1)"``, ``"[0, inf)"``, ``"(0, 10]"``; :func:`check_numbers`
            enforces it (and finiteness of every float field, with or without an interval).
    """
    if interval is not None:
        Interval.parse(interval)  # a malformed interval fails where it is declared
    metadata = {
        "help": help,
        "metavar": metavar,
        "choices": None if choices is None else tuple(choices),
        "parse": parse,
        "flag": flag,
        "cli": cli,
        "required": required,
        "interval": interval,
    }
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def nested(
    factory: Callable[[], Any],
    *,
    prefix: str | None = None,
    exclude: Iterable[str] = (),
    cli: bool = True,
) -> Any:
    """A nested config field. Its leaves get flags ``--<prefix><leaf>`` (``prefix`` defaults to
    ``<field-name>-``; ``""`` flattens them); ``exclude`` names leaves kept off the CLI."""
    return field(
        default_factory=factory,
        metadata={"nested": True, "prefix": prefix, "exclude": tuple(exclude), "cli": cli},
    )


def argument_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` with its ``ValueError`` turned into argparse's error (one line, exit 2)."""

    def wrapped(text: str):
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    wrapped.__name__ = parse.__name__
    return wrapped


#: The metavar of every ``--device`` flag.
DEVICE_METAVAR = "auto|cpu|cuda[:N]"


def device_option(help: str) -> Any:
    """The ``--device`` field every stage shares: ``auto`` by default (CUDA when torch sees a
    GPU, else CPU), checked as :func:`affprobe.device.check_device` checks it."""
    return option("auto", parse=argument_type(check_device), metavar=DEVICE_METAVAR,
                  help=f"{help}; auto: CUDA when torch sees a GPU, else CPU")


def dtype_option(help: str) -> Any:
    """The ``--dtype`` field every model-loading stage shares: ``auto`` by default."""
    return option("auto", choices=DTYPES,
                  help=f"{help}; auto: float32 on CPU, the checkpoint's own dtype on CUDA")


def split_list(text: str) -> tuple[str, ...]:
    """``"a, b,c"`` -> ``("a", "b", "c")``."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def int_list(text: str) -> tuple[int, ...]:
    """``"41,42,43"`` -> ``(41, 42, 43)``, with an error naming the text."""
    try:
        return tuple(int(part) for part in split_list(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None


def float_list(text: str) -> tuple[float, ...]:
    """``"525,525,320,240"`` -> floats, with an error naming the text."""
    try:
        return tuple(float(part) for part in split_list(text))
    except ValueError:
        message = f"expected comma-separated numbers, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None


@dataclass(frozen=True)
class Interval:
    """A range of numbers, open or closed at each end (``"(0, 1]"``)."""

    low: float
    high: float
    low_open: bool
    high_open: bool

    @classmethod
    def parse(cls, text: str) -> Interval:
        """``"(0, 1]"`` -> ``Interval(0.0, 1.0, True, False)``; ``inf`` and ``-inf`` allowed."""
        body = text.strip()
        try:
            low, high = (float(part) for part in body[1:-1].split(","))
        except ValueError:
            low = high = math.nan
        if body[:1] not in "([" or body[-1:] not in ")]" or not low <= high:
            raise ValueError(f"interval {text!r}: expected the form '(low, high]'")
        return cls(low, high, body[0] == "(", body[-1] == ")")

    def __contains__(self, value: float) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def __str__(self) -> str:
        def end(x: float) -> str:
            if math.isinf(x):
                return "inf" if x > 0 else "-inf"
            return str(int(x)) if x == int(x) else f"{x:g}"

        return (f"{'(' if self.low_open else '['}{end(self.low)}, {end(self.high)}"
                f"{')' if self.high_open else ']'}")


def _numbers(value: Any) -> list[Any]:
    items = value if isinstance(value, (tuple, list)) else (value,)
    return [v for v in items if isinstance(v, (int, float)) and not isinstance(v, bool)]


def check_numbers(config: Any, prefix: str = "") -> None:
    """Every number of ``config`` (nested configs too) finite and inside its field's interval.

    A ``ValueError`` names the flag (a nested config's with its prefix, as
    :func:`add_config_arguments` spells it; ``prefix`` is that of ``config`` itself), the range
    and the value. Call it first in ``validate()``.

    Example:
        >>> @dataclass
        ... class Fit:
        ...     tau: float = option(0.5, help="threshold", interval="(0, 1)")
        ...     lr: float = option(1e-3, help="learning rate")
        >>> check_numbers(Fit(tau=2.0))
        Traceback (most recent call last):
        ...
        ValueError: --tau: expected a number in (0, 1), got 2.0
        >>> check_numbers(Fit(lr=float("nan")))
        Traceback (most recent call last):
        ...
        ValueError: --lr: expected a finite number, got nan
    """
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            sub = f.metadata.get("prefix", "") if f.metadata.get("nested") else ""
            check_numbers(value, prefix + (f"{f.name.replace('_', '-')}-" if sub is None else sub))
            continue
        flag = "--" + prefix + (f.metadata.get("flag") or f.name.replace("_", "-"))
        interval = f.metadata.get("interval")
        for number in _numbers(value):
            if not math.isfinite(number):
                raise ValueError(f"{flag}: expected a finite number, got {number}")
            if interval is not None and number not in Interval.parse(interval):
                raise ValueError(f"{flag}: expected a number in {Interval.parse(interval)}, "
                                 f"got {number}")


@dataclass(frozen=True)
class Leaf:
    """One command-line option: where it sits in the config and how it is parsed."""

    path: tuple[str, ...]
    flag: str
    dest: str
    default: Any
    kind: str  # "bool", "value"
    parse: Callable[[str], Any] | None
    help: str
    metavar: str | None
    choices: tuple[Any, ...] | None
    required: bool
    interval: str | None = None


@dataclass
class ConfigSpec:
    """The flags a config was given on a parser; :func:`config_from_arguments` reads them."""

    config: Any
    leaves: list[Leaf]

    @property
    def flags(self) -> list[str]:
        return [leaf.flag for leaf in self.leaves]


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _parser_for(tp: Any, where: str) -> Callable[[str], Any]:
    base, _ = _unwrap_optional(tp)
    if base in (str, int, float):
        return base
    if typing.get_origin(base) is tuple:
        item = typing.get_args(base)[0]
        if item is str:
            return split_list
        if item is int:
            return int_list
        if item is float:
            return float_list
    raise TypeError(f"config field {where} of type {tp} needs an explicit parse= in option()")


def _leaves(
    config: Any, path: tuple[str, ...], prefix: str, exclude: frozenset[str]
) -> list[Leaf]:
    cls = config if isinstance(config, type) else type(config)
    hints = typing.get_type_hints(cls)
    out: list[Leaf] = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if not meta.get("cli", True) or f.name in exclude:
            continue
        value = _default(config, f)
        if meta.get("nested"):
            sub_prefix = meta.get("prefix")
            sub_prefix = f"{f.name.replace('_', '-')}-" if sub_prefix is None else sub_prefix
            out += _leaves(value, (*path, f.name), prefix + sub_prefix,
                           frozenset(meta.get("exclude", ())))
            continue
        if "help" not in meta:
            raise TypeError(f"config field {cls.__name__}.{f.name} has no option() (help text)")
        flag = "--" + prefix + (meta.get("flag") or f.name.replace("_", "-"))
        tp, _ = _unwrap_optional(hints[f.name])
        kind = "bool" if tp is bool else "value"
        parse = None if kind == "bool" else (meta.get("parse") or _parser_for(hints[f.name],
                                                                             f.name))
        out.append(
            Leaf(
                path=(*path, f.name),
                flag=flag,
                dest=flag[2:].replace("-", "_"),
                default=value,
                kind=kind,
                parse=parse,
                help=meta["help"],
                metavar=meta.get("metavar"),
                choices=meta.get("choices"),
                required=bool(meta.get("required")),
                interval=meta.get("interval"),
            )
        )
    return out


def _default(config: Any, f: dataclasses.Field) -> Any:
    if not isinstance(config, type):
        return getattr(config, f.name)
    if f.default is not _MISSING:
        return f.default
    if f.default_factory is not _MISSING:
        return f.default_factory()
    return None


def add_config_arguments(
    parser: argparse.ArgumentParser,
    config: Any,
    *,
    exclude: Iterable[str] = (),
    prefix: str = "",
) -> ConfigSpec:
    """Add a flag for every field of ``config`` (a dataclass or an instance: its values are the
    defaults); ``exclude`` names top-level fields to leave out. Returns the spec to read back."""
    leaves = _leaves(config, (), prefix, frozenset(exclude))
    seen: dict[str, Leaf] = {}
    for leaf in leaves:
        if leaf.flag in seen:
            first = seen[leaf.flag]
            if first.default != leaf.default or first.kind != leaf.kind:
                raise ValueError(
                    f"flag {leaf.flag} is shared by {'.'.join(first.path)} (default "
                    f"{first.default!r}) and {'.'.join(leaf.path)} (default {leaf.default!r}); "
                    "give them the same default or distinct flags"
                )
            continue
        seen[leaf.flag] = leaf
        help_text = leaf.help
        if leaf.kind == "bool":
            # A bool defaulting to None is three-way: unset (None), --flag, --no-flag.
            unset = leaf.default is None
            action = argparse.BooleanOptionalAction if leaf.default or unset else "store_true"
            if not unset:
                help_text += f" (default: {leaf.flag if leaf.default else 'off'})"
            parser.add_argument(leaf.flag, dest=leaf.dest, action=action,
                                default=None if unset else bool(leaf.default),
                                help=help_text.replace("%", "%%"))
            continue
        shown = leaf.default
        if isinstance(shown, tuple):
            shown = ",".join(str(v) for v in shown)
        notes = [] if shown in (None, "") or leaf.required else [f"default: {shown}"]
        if leaf.interval is not None:
            notes.append(f"range: {Interval.parse(leaf.interval)}")
        if notes:
            help_text = f"{help_text} ({'; '.join(notes)})"
        parser.add_argument(
            leaf.flag,
            dest=leaf.dest,
            type=leaf.parse,
            default=None if leaf.required else leaf.default,
            metavar=leaf.metavar,
            choices=leaf.choices,
            required=leaf.required,
            help=help_text.replace("%", "%%"),
        )
    return ConfigSpec(config=config, leaves=leaves)


def _replace(config: Any, path: tuple[str, ...], value: Any) -> Any:
    head, *rest = path
    if rest:
        value = _replace(getattr(config, head), tuple(rest), value)
    return dataclasses.replace(config, **{head: value})


def config_from_arguments(spec: ConfigSpec, args: argparse.Namespace, **overrides: Any) -> Any:
    """The config ``spec`` was built from, with every flag's parsed value (and ``overrides``,
    top-level field values set by the caller) filled in. Every field needs a default."""
    base = spec.config
    config = base() if isinstance(base, type) else dataclasses.replace(base)
    for leaf in spec.leaves:
        config = _replace(config, leaf.path, getattr(args, leaf.dest))
    return dataclasses.replace(config, **overrides) if overrides else config


def config_fields(config: Any, *, exclude: Iterable[str] = ()) -> list[tuple[str, ...]]:
    """Every leaf field path of a config that is meant to have a flag (``cli`` not False)."""
    return [leaf.path for leaf in _leaves(config, (), "", frozenset(exclude))]
