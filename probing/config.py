"""The configs of the probing stages: the one source of every default and of every flag.

:class:`ExtractConfig` is ``probe extract``, :class:`SweepConfig` (with :class:`LinearSettings`
and :class:`MLPSettings`, which live beside their solvers in :mod:`probing.probes.settings`) is
``probe sweep``, :class:`ReportConfig` is ``probe report``, and :class:`RunConfig` composes the
three for ``probe run``. The vocabulary they check against (``POOLS``, ``PROBES``) is
:mod:`probing.vocab`'s. Every field declares its flag
(``affprobe.config.option``); the commands generate their flags from these classes and build
the configs back from the parsed flags. Each config is written to the ``run.json`` of what it
made.

``validate()`` checks a config completely (layer syntax, seeds, probes, split, device, dtype,
sizes, conditions) before any model loads or any state is read; it starts with
``affprobe.config.check_numbers``: every number finite and inside the interval its field
declares (``--mlp-lr`` in (0, 10], ``--linear-tol`` > 0, seeds >= 0, ...), named by its flag.

Example:
    >>> SweepConfig(probes=("linear", "mlp")).mlp.hidden
    512
    >>> SweepConfig(layers="10-20").validate()
    Traceback (most recent call last):
    ...
    ValueError: bad layer spec '10-20'; expected all, last, a list (0,15,28) or a range (10:20)
    >>> parse_layers("10:12", num_states=29)
    [10, 11, 12]
    >>> SweepConfig(linear=LinearSettings(C=float("nan"))).validate()
    Traceback (most recent call last):
    ...
    ValueError: --linear-c: expected a finite number, got nan
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from affprobe.config import argument_type, check_numbers, device_option, nested, option
from affprobe.device import check_device
from probing.extract.config import ExtractConfig  # nested below; users import it from here
from probing.flags import MODEL_METAVAR
from probing.probes.settings import LinearSettings, MLPSettings  # nested below; users import here
from probing.vocab import PROBES, at_least, check_probe
from prompts.splits import HELD_OUT_GROUPS, check_split_kind

LAYER_SPEC_HELP = "all, last, a list 0,15,28 or an inclusive range 10:20"
MIXED_HELP = ("compare stores extracted with different settings that change the states (image "
              "transform, pooling, dtype, prompt format, layer convention); the difference is "
              "noted under every table and figure")


def _layer_list(spec: str) -> list[int]:
    """The layers a list or range spec names; ``ValueError`` on bad syntax."""
    try:
        if ":" in spec:
            start, stop = (int(x) for x in spec.split(":"))
            layers = list(range(start, stop + 1))
            if not layers:
                raise ValueError(f"empty layer range {spec!r} (ranges are inclusive: 10:20)")
            return layers
        layers = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError as err:
        if "empty layer range" in str(err):
            raise
        raise ValueError(
            f"bad layer spec {spec!r}; expected all, last, a list (0,15,28) or a range (10:20)"
        ) from None
    if not layers:
        raise ValueError(f"no layers in {spec!r}")
    return layers


def check_layer_spec(spec: str) -> str:
    """``spec`` if its syntax is valid (``all``, ``last``, ``0,15,28``, ``10:20``), else a
    ``ValueError``; :func:`parse_layers` checks the range against a model."""
    if spec.strip() not in ("all", "last"):
        _layer_list(spec.strip())
    return spec


def parse_layers(spec: str, num_states: int, what: str = "the store") -> list[int]:
    """Hidden-state indices from ``all`` | ``last`` | ``0,15,28`` | ``10:20`` (inclusive).

    ``num_states`` is ``L + 1`` (indices ``0..L``). Raises ``ValueError`` for anything out of range.
    """
    spec = spec.strip()
    last = num_states - 1
    if spec == "all":
        return list(range(num_states))
    if spec == "last":
        return [last]
    layers = _layer_list(spec)
    bad = [layer for layer in layers if not 0 <= layer <= last]
    if bad:
        raise ValueError(
            f"layer {bad[0]} is out of range: {what} has hidden states 0..{last} "
            f"(0 = embeddings, {last} = last layer)"
        )
    return sorted(set(layers))


#: Seeds of splits and MLP initialisations (``numpy.random.RandomState`` takes 32-bit seeds).
SEED_INTERVAL = "[0, 4294967295]"


def held_out_option() -> Any:
    """The ``--held-out-groups`` option of every command that splits a store."""
    return option(HELD_OUT_GROUPS, metavar="K", interval="[1, inf)",
                  help="groups the phrase split holds out of each (object, label); the paper's "
                  "3 of each pair's 10 phrasings")


@dataclass
class SweepConfig:
    """What a sweep runs; written to ``run.json`` next to its results.

    Attributes:
        layers: ``all``, ``last``, a list ``0,15,28`` or an inclusive range ``10:20``.
        probes: any of ``linear``, ``mlp``.
        seeds: one split (and MLP initialisation) per seed.
        split: ``phrase`` (held-out groups of each (object, label): phrasings, the paper's
            protocol), ``column:NAME`` (held-out values of an index column, e.g. a scene) or
            ``instance`` (held-out images; leaks identical instruction strings, kept to show
            the leak); :mod:`prompts.splits`.
        held_out_groups: the groups ``phrase`` holds out of each (object, label) cell.
        mlp_layers: layers for the MLP (same syntax), None = ``layers``.
        permutations, bootstrap: resamples for Delta's p-value and interval (0 = skip).
        control_task: also fit the control task and report selectivity.
        device: ``auto`` (CUDA when torch sees a GPU, else CPU), ``cpu``, ``cuda``
            (``cuda:N``).
        threads: torch CPU threads while fitting; None = one on CPU for hidden size < 512 or on
            machines with 2 cores or fewer (where thread synchronisation costs more than it
            gains), else torch's default.
        allow_mixed: sweep stores whose extraction differs in what changes the states (image
            transform, pooling, dtype, prompt format, ...: :mod:`probing.comparability`); the
            differences go into ``run.json`` and under every table and figure of the report.
        linear, mlp: the probes' hyper-parameters.
    """

    layers: str = option("all", metavar="SPEC", help=LAYER_SPEC_HELP)
    probes: tuple[str, ...] = option(("linear",), metavar="LIST", help="linear and/or mlp")
    seeds: tuple[int, ...] = option(
        (41, 42, 43), metavar="LIST", help="one split and MLP initialisation per seed",
        interval=SEED_INTERVAL,
    )
    split: str = option(
        "phrase", parse=argument_type(check_split_kind), metavar="KIND",
        help="phrase: held-out groups of each (object, label), the paper's phrasings; "
        "column:NAME: held-out values of an index column; instance: held-out images (leaks)",
    )
    held_out_groups: int = held_out_option()
    mlp_layers: str | None = option(
        None, metavar="SPEC", help="layers for the MLP only, e.g. last (default: --layers)"
    )
    permutations: int = option(
        1000, metavar="N", help="paired permutations for Delta's p-value (0 skips)",
        interval="[0, inf)",
    )
    bootstrap: int = option(
        1000, metavar="N", help="paired bootstrap resamples for Delta's 95% interval (0 skips)"
    )
    control_task: bool = option(
        False, help="also fit the control task (a random label per instruction), report selectivity"
    )
    device: str = device_option("where the probes are fitted")
    threads: int | None = option(
        None, metavar="N",
        help="torch CPU threads while fitting (default: one on CPU for hidden size < 512 or "
        "with 2 cores or fewer, else torch's)", interval="[1, inf)",
    )
    allow_mixed: bool = option(False, help=MIXED_HELP)
    linear: LinearSettings = nested(LinearSettings)
    mlp: MLPSettings = nested(MLPSettings)

    def __post_init__(self) -> None:
        self.probes = tuple(self.probes)
        self.seeds = tuple(int(s) for s in self.seeds)

    def layer_spec(self, probe: str) -> str:
        """The layers ``probe`` is fitted on."""
        return self.mlp_layers if probe == "mlp" and self.mlp_layers else self.layers

    def validate(self) -> SweepConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        check_layer_spec(self.layers)
        if self.mlp_layers is not None:
            check_layer_spec(self.mlp_layers)
        bad = [p for p in self.probes if p not in PROBES]
        if bad or not self.probes:
            raise ValueError(f"unknown probe(s) {bad}; expected any of {', '.join(PROBES)}")
        check_split_kind(self.split)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {list(self.seeds)}")
        at_least("bootstrap", self.bootstrap, 0)
        check_device(self.device)
        self.linear.validate()
        self.mlp.validate()
        return self


@dataclass
class ReportConfig:
    """What a report shows; written to its ``run.json``.

    Attributes:
        probe: the probe of Fig. 5 and Tab. 6.
        control: the control model, first in Tab. 6 and the plots (None: the sweeps' order).
        note: a paragraph under the plots; title: the first heading.
        allow_mixed: report stores whose extraction differs in what changes the states
            (:mod:`probing.comparability`), the difference noted under every table and figure.
    """

    probe: str = option("linear", choices=PROBES, help="the probe of Fig. 5 and Tab. 6")
    control: str | None = option(
        None, metavar="MODEL",
        help="the control model: first in Tab. 6 and the plots, as the paper's Qwen3-VL-2B "
        "before Psi0 (default: the sweeps' order)",
    )
    note: str | None = option(None, metavar="TEXT", help="a paragraph shown under the plots")
    title: str = option(
        "Affordance probing report", metavar="TEXT", help="the first heading of REPORT.md"
    )
    allow_mixed: bool = option(False, help=MIXED_HELP)

    def validate(self) -> ReportConfig:
        check_probe(self.probe)
        return self


def _run_sweep() -> SweepConfig:
    return SweepConfig(probes=("linear", "mlp"))


@dataclass
class RunConfig:
    """Everything ``run`` does (extract both models, sweep, report); written into the report's
    ``run.json``.

    Attributes:
        model: the model probed (registry name, checkpoint folder or hub id).
        control: the control model sharing its backbone (None: the model alone).
        out: the output folder (``stores/<model>/``, ``sweep/``, the report).
        checkpoint, control_checkpoint: local folders to read the models from.
        text_baseline: a text-only model extracted on ``instruction_only`` with mean pooling
            (the report's text-only row), or None.
        extract: the extraction settings of both models (``run`` sets each one's ``model``,
            ``checkpoint`` and ``out``, the sweep's ``split`` and ``held_out_groups`` for the
            concept set's check, and gives the control the model's image transform).
        sweep: the sweep settings (default: linear and MLP probes).
        report: the report settings (``run`` sets its ``control``, and its ``allow_mixed`` to
            the sweep's).
    """

    model: str = option("tiny", required=True, metavar=MODEL_METAVAR, help="the model probed")
    control: str | None = option(
        None, metavar=MODEL_METAVAR, help="the control model sharing its backbone"
    )
    out: str | None = option(
        None, required=True, metavar="DIR", help="output folder: stores/, sweep/ and the report"
    )
    checkpoint: str | None = option(None, metavar="PATH", help="read --model from this folder")
    control_checkpoint: str | None = option(
        None, metavar="PATH", help="read --control from this folder"
    )
    text_baseline: str | None = option(
        None, metavar=MODEL_METAVAR,
        help="a text-only model (e.g. minilm, a sentence encoder) probed on instruction_only "
        "with mean pooling: the report's text-only row",
    )
    extract: ExtractConfig = nested(
        ExtractConfig, prefix="", exclude=("model", "out", "checkpoint", "split",
                                           "held_out_groups")
    )
    sweep: SweepConfig = nested(_run_sweep, prefix="")
    report: ReportConfig = nested(ReportConfig, prefix="report-",
                                  exclude=("control", "allow_mixed"))

    def models(self) -> list[tuple[str, str | None]]:
        """``(model, checkpoint)`` of the model and, if given, the control and the text
        baseline."""
        models = [(self.model, self.checkpoint)]
        if self.control is not None:
            models.append((self.control, self.control_checkpoint))
        if self.text_baseline is not None:
            models.append((self.text_baseline, None))
        return models

    def validate(self) -> RunConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        if not self.out:
            raise ValueError("no output folder given (out)")
        if self.control is not None and self.control == self.model:
            raise ValueError(f"the control model must differ from the model ({self.model!r})")
        if self.text_baseline is not None and self.text_baseline in (self.model, self.control):
            raise ValueError(f"the text baseline must differ from the model and the control "
                             f"({self.text_baseline!r})")
        dataclasses.replace(self.extract, model=self.model, out=self.out).validate()
        self.sweep.validate()
        self.report.validate()
        if self.report.probe not in self.sweep.probes:
            raise ValueError(
                f"the report's probe {self.report.probe!r} is not swept "
                f"(probes {', '.join(self.sweep.probes)})"
            )
        return self


def check_router_layer(text: str) -> str:
    """``text`` if it is ``best`` or a ``hidden_states`` index (an integer >= 0), else
    ``ValueError``."""
    text = str(text).strip()
    if text != "best" and not text.isdigit():
        raise ValueError(f"bad router layer {text!r}; expected best or a hidden_states index "
                         "(0 = embeddings)")
    return text


@dataclass
class RouterConfig:
    """What ``probe router`` fits; written to the router folder's ``run.json``.

    Attributes:
        layer: a ``hidden_states`` index, or ``best``: the layer of highest mean validation
            accuracy of ``probe`` on validation phrasings carved from the seed's training
            phrasings (:mod:`probing.layer_choice`), ties to the lower; the test phrasings are
            not used.
        probe: ``linear`` or ``mlp``, with the sweep's settings (``linear``, ``mlp``).
        seed: the phrase split (held-out test phrasings) and the MLP's initialisation.
        validation_phrasings: with ``best``, the training phrasings of each pair held out for
            validation in each draw.
        validation_seeds: with ``best``, one draw of the validation phrasings per seed.
        device: where the probe is fitted (``auto``: CUDA when torch sees a GPU, else CPU).
    """

    layer: str = option("best", required=True, parse=argument_type(check_router_layer),
                        metavar="N|best",
                        help="the hidden_states index the router reads, or best: the layer of "
                        "highest validation accuracy, on phrasings carved from the training "
                        "phrasings (the test phrasings stay unseen)")
    probe: str = option("linear", choices=PROBES, help="the router's probe")
    seed: int = option(42, metavar="SEED",
                       help="the phrase split it is fitted and scored on (and the MLP's init)",
                       interval=SEED_INTERVAL)
    held_out_groups: int = held_out_option()
    validation_phrasings: int = option(
        2, metavar="N",
        help="with --layer best: training phrasings of each pair held out for validation",
    )
    validation_seeds: tuple[int, ...] = option(
        (1, 2, 3), metavar="LIST",
        help="with --layer best: one draw of the validation phrasings per seed",
        interval="[0, inf)",
    )
    device: str = device_option("where the probe is fitted")
    linear: LinearSettings = nested(LinearSettings)
    mlp: MLPSettings = nested(MLPSettings)

    def __post_init__(self) -> None:
        self.layer = str(self.layer).strip()
        self.validation_seeds = tuple(int(s) for s in self.validation_seeds)

    @property
    def fixed_layer(self) -> int | None:
        """The layer asked for, or None for ``best``."""
        return None if self.layer == "best" else int(self.layer)

    def validate(self) -> RouterConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        check_router_layer(self.layer)
        check_probe(self.probe)
        at_least("validation_phrasings", self.validation_phrasings, 1)
        seeds = self.validation_seeds
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"validation seeds must be distinct and at least one, got "
                             f"{list(seeds)}")
        check_device(self.device)
        self.linear.validate()
        self.mlp.validate()
        return self
