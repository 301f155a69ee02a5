"""The configs of the probing stages: the one source of every default and of every flag.

:class:`ExtractConfig` is ``probe extract``, :class:`SweepConfig` (with :class:`LinearSettings`
and :class:`MLPSettings`) is ``probe sweep``, :class:`ReportConfig` is ``probe report``, and
:class:`RunConfig` composes the three for ``probe run``. Every field declares its flag
(``affprobe.config.option``); the commands generate their flags from these classes and build
the configs back from the parsed flags. Each config is written to the ``run.json`` of what it
made.

``validate()`` checks a config completely (layer syntax, seeds, probes, split, device, dtype,
sizes, conditions) before any model loads or any state is read.

Example:
    >>> SweepConfig(probes=("linear", "mlp")).mlp.hidden
    512
    >>> SweepConfig(layers="10-20").validate()
    Traceback (most recent call last):
    ...
    ValueError: bad layer spec '10-20'; expected all, last, a list (0,15,28) or a range (10:20)
    >>> parse_layers("10:12", num_states=29)
    [10, 11, 12]
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

from affprobe.config import nested, option, split_list
from affprobe.device import check_device
from probing.families import VISION_KINDS, default_conditions, default_pool
from probing.models import DTYPES, REGISTRY
from probing.samples import CONDITIONS, OPTIONAL_CONDITIONS, check_condition, condition_has_image
from probing.transforms import CHOICES_TEXT, check_image_transform
from prompts.splits import SPLIT_KINDS

POOLS: tuple[str, ...] = ("last", "mean")
PROBES: tuple[str, ...] = ("linear", "mlp")
LAYER_SPEC_HELP = "all, last, a list 0,15,28 or an inclusive range 10:20"
_DEVICE_METAVAR = "auto|cpu|cuda[:N]"
_MODEL_METAVAR = "NAME|PATH|HUB_ID"


def _argument_error(parse):
    """``parse`` with its ``ValueError`` turned into argparse's error (a usage line, exit 2)."""

    def wrapped(text: str):
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    wrapped.__name__ = parse.__name__
    return wrapped


def _conditions(text: str) -> tuple[str, ...]:
    names = split_list(text)
    if not names:
        raise ValueError("expected at least one condition")
    return tuple(check_condition(name) for name in names)


parse_conditions = _argument_error(_conditions)
parse_device = _argument_error(check_device)
parse_image_transform = _argument_error(check_image_transform)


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


def _at_least(name: str, value: float | None, low: float, *, strict: bool = False) -> None:
    if value is None:
        return
    if value < low or (strict and value == low):
        relation = ">" if strict else ">="
        raise ValueError(f"{name} must be {relation} {low}, got {value}")


@dataclass
class ExtractConfig:
    """What ``probe extract`` does; written to the store's ``run.json``."""

    model: str = option(
        "tiny", required=True, metavar=_MODEL_METAVAR,
        help=f"registry name ({', '.join(REGISTRY)}), a checkpoint folder, or owner/name",
    )
    checkpoint: str | None = option(
        None, metavar="PATH", help="read the model from this local folder"
    )
    out: str | None = option(
        None, required=True, metavar="DIR",
        help="the store folder (created; a compatible partial run in it is resumed)",
    )
    conditions: tuple[str, ...] | None = option(
        None, parse=parse_conditions, metavar="LIST",
        help=f"comma-separated, of {', '.join(CONDITIONS + OPTIONAL_CONDITIONS)} (default: "
        f"{','.join(CONDITIONS)}; instruction_only for a text-only model)",
    )
    images: str | None = option(
        None, metavar="DIR", help="a UMD-layout folder (default: the embedded synthetic set)"
    )
    per_category: int = option(4, metavar="N", help="images picked per category")
    image_transform: str | None = option(
        None, parse=parse_image_transform, metavar="NAME",
        help=f"resize each image before the processor sees it: {CHOICES_TEXT} "
        "(probing.transforms); default: the model's own (psi0: psi0-he; qwen3-vl-2b: native)",
    )
    dtype: str = option(
        "auto", choices=DTYPES,
        help="model dtype; auto: float32 on CPU, the checkpoint's own dtype on CUDA",
    )
    device: str = option(
        "auto", parse=parse_device, metavar=_DEVICE_METAVAR,
        help="auto: CUDA when torch sees a GPU (cuda:LOCAL_RANK under torchrun), else CPU",
    )
    batch_size: int = option(8, metavar="N", help="inputs per forward pass")
    pool: str | None = option(
        None, choices=POOLS,
        help="last: the last prompt token (the paper's); mean: the mean over the prompt's tokens "
        "(default: last; mean for a text encoder such as minilm)",
    )
    resume: bool = option(
        True, help="continue a compatible partial run in the store folder; --no-resume starts over"
    )
    allow_download: bool = option(False, help="fetch missing checkpoints from the Hugging Face hub")
    allow_pickle: bool = option(
        False, help="accept a folder holding only pickled (.bin) weights; only for trusted ones"
    )
    trust_remote_code: bool = option(
        False, help="run model and processor code shipped in the checkpoint folder (a model "
        "type transformers does not know); only for trusted ones",
    )
    threads: int | None = option(
        None, metavar="N",
        help="torch CPU threads (default: one on CPU for hidden size < 512, else torch's)",
    )

    def __post_init__(self) -> None:
        if self.conditions is not None:
            self.conditions = tuple(self.conditions)

    def validate(self) -> ExtractConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        if not self.model:
            raise ValueError("no model given")
        if not self.out:
            raise ValueError("no store folder given (out)")
        if self.conditions is not None and not self.conditions:
            raise ValueError("no conditions given")
        for condition in self.conditions or ():
            check_condition(condition)
        if self.dtype not in DTYPES:
            raise ValueError(f"unknown dtype {self.dtype!r}; expected one of {', '.join(DTYPES)}")
        check_device(self.device)
        if self.image_transform is not None:
            check_image_transform(self.image_transform)
        if self.pool is not None and self.pool not in POOLS:
            raise ValueError(f"unknown pool {self.pool!r}; expected one of {', '.join(POOLS)}")
        _at_least("per_category", self.per_category, 1)
        _at_least("batch_size", self.batch_size, 1)
        _at_least("threads", self.threads, 1)
        return self

    def for_kind(self, kind: str) -> ExtractConfig:
        """This config with the model's defaults filled in (:mod:`probing.families`: the
        conditions and pooling of a model of ``kind``); ``ValueError`` when a text-only model is
        asked for a condition showing an image."""
        conditions = self.conditions or default_conditions(kind)
        bad = [c for c in conditions if condition_has_image(c)]
        if kind not in VISION_KINDS and bad:
            raise ValueError(
                f"model {self.model!r} is text-only ({kind}): it runs instruction_only, not "
                f"{', '.join(bad)}; pass --conditions instruction_only"
            )
        return dataclasses.replace(self, conditions=tuple(conditions),
                                   pool=self.pool or default_pool(kind))


@dataclass
class LinearSettings:
    """The linear probe's fixed hyper-parameters (``LogisticRegression``'s meaning of C)."""

    C: float = option(
        1.0, flag="c", metavar="C", help="inverse L2 strength, as LogisticRegression's C"
    )
    tol: float = option(
        1e-4, metavar="TOL", help="a problem stops when its max |gradient| is below this"
    )
    max_iter: int = option(1000, metavar="N", help="L-BFGS iterations at most (per phase)")
    bf16_warmup: bool | None = option(
        None,
        help="solve first with bfloat16 products, then polish in float32 (same optimum); "
        "default: where bfloat16 is fast (probing.probes.bf16_is_fast)",
    )

    def validate(self) -> None:
        _at_least("linear C", self.C, 0, strict=True)
        _at_least("linear tol", self.tol, 0, strict=True)
        _at_least("linear max_iter", self.max_iter, 1)


@dataclass
class MLPSettings:
    """The MLP probe's fixed hyper-parameters (``MLPClassifier``'s defaults)."""

    hidden: int = option(512, metavar="N", help="hidden ReLU units")
    alpha: float = option(1e-4, metavar="ALPHA", help="L2 penalty, as MLPClassifier's alpha")
    lr: float = option(1e-3, metavar="LR", help="Adam's learning rate")
    batch_size: int = option(200, metavar="N", help="training rows per Adam step")
    max_epochs: int = option(200, metavar="N", help="epochs at most")
    tol: float = option(
        1e-4, metavar="TOL", help="an epoch counts as an improvement when the loss drops by this"
    )
    n_iter_no_change: int = option(
        10, flag="patience", metavar="N",
        help="stop after more epochs than this without improvement",
    )

    def validate(self) -> None:
        for name in ("hidden", "batch_size", "max_epochs", "n_iter_no_change"):
            _at_least(f"mlp {name}", getattr(self, name), 1)
        _at_least("mlp alpha", self.alpha, 0)
        _at_least("mlp lr", self.lr, 0, strict=True)
        _at_least("mlp tol", self.tol, 0)


@dataclass
class SweepConfig:
    """What a sweep runs; written to ``run.json`` next to its results.

    Attributes:
        layers: ``all``, ``last``, a list ``0,15,28`` or an inclusive range ``10:20``.
        probes: any of ``linear``, ``mlp``.
        seeds: one split (and MLP initialisation) per seed.
        split: ``phrase`` (held-out phrasings, the paper's protocol) or ``instance`` (held-out
            images; leaks identical instruction strings, kept to show the leak).
        mlp_layers: layers for the MLP (same syntax), None = ``layers``.
        permutations, bootstrap: resamples for Delta's p-value and interval (0 = skip).
        control_task: also fit the control task and report selectivity.
        device: ``cpu``, ``cuda`` (``cuda:N``), ``auto``.
        threads: torch CPU threads while fitting; None = one on CPU for hidden size < 512 or on
            machines with 2 cores or fewer (where thread synchronisation costs more than it
            gains), else torch's default.
        linear, mlp: the probes' hyper-parameters.
    """

    layers: str = option("all", metavar="SPEC", help=LAYER_SPEC_HELP)
    probes: tuple[str, ...] = option(("linear",), metavar="LIST", help="linear and/or mlp")
    seeds: tuple[int, ...] = option(
        (41, 42, 43), metavar="LIST", help="one split and MLP initialisation per seed"
    )
    split: str = option(
        "phrase", choices=SPLIT_KINDS,
        help="phrase: held-out phrasings (the paper's); instance: held-out images (leaks)",
    )
    mlp_layers: str | None = option(
        None, metavar="SPEC", help="layers for the MLP only, e.g. last (default: --layers)"
    )
    permutations: int = option(
        1000, metavar="N", help="paired permutations for Delta's p-value (0 skips)"
    )
    bootstrap: int = option(
        1000, metavar="N", help="paired bootstrap resamples for Delta's 95% interval (0 skips)"
    )
    control_task: bool = option(
        False, help="also fit the control task (a random label per instruction), report selectivity"
    )
    device: str = option(
        "cpu", parse=parse_device, metavar=_DEVICE_METAVAR, help="where the probes are fitted"
    )
    threads: int | None = option(
        None, metavar="N",
        help="torch CPU threads while fitting (default: one on CPU for hidden size < 512 or "
        "with 2 cores or fewer, else torch's)",
    )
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
        check_layer_spec(self.layers)
        if self.mlp_layers is not None:
            check_layer_spec(self.mlp_layers)
        bad = [p for p in self.probes if p not in PROBES]
        if bad or not self.probes:
            raise ValueError(f"unknown probe(s) {bad}; expected any of {', '.join(PROBES)}")
        if self.split not in SPLIT_KINDS:
            raise ValueError(
                f"unknown split {self.split!r}; expected one of {', '.join(SPLIT_KINDS)}"
            )
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {list(self.seeds)}")
        _at_least("permutations", self.permutations, 0)
        _at_least("bootstrap", self.bootstrap, 0)
        check_device(self.device)
        _at_least("threads", self.threads, 1)
        self.linear.validate()
        self.mlp.validate()
        return self


@dataclass
class ReportConfig:
    """What a report shows; written to its ``run.json``."""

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

    def validate(self) -> ReportConfig:
        if self.probe not in PROBES:
            raise ValueError(f"unknown probe {self.probe!r}; expected one of {', '.join(PROBES)}")
        return self


def _run_sweep() -> SweepConfig:
    return SweepConfig(probes=("linear", "mlp"), device="auto")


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
            ``checkpoint`` and ``out``, and gives the control the model's image transform).
        sweep: the sweep settings (default: linear and MLP probes, ``device="auto"``).
        report: the report settings (``run`` sets its ``control``).
    """

    model: str = option("tiny", required=True, metavar=_MODEL_METAVAR, help="the model probed")
    control: str | None = option(
        None, metavar=_MODEL_METAVAR, help="the control model sharing its backbone"
    )
    out: str | None = option(
        None, required=True, metavar="DIR", help="output folder: stores/, sweep/ and the report"
    )
    checkpoint: str | None = option(None, metavar="PATH", help="read --model from this folder")
    control_checkpoint: str | None = option(
        None, metavar="PATH", help="read --control from this folder"
    )
    text_baseline: str | None = option(
        None, metavar=_MODEL_METAVAR,
        help="a text-only model (e.g. minilm, a sentence encoder) probed on instruction_only "
        "with mean pooling: the report's text-only row",
    )
    extract: ExtractConfig = nested(
        ExtractConfig, prefix="", exclude=("model", "out", "checkpoint")
    )
    sweep: SweepConfig = nested(_run_sweep, prefix="")
    report: ReportConfig = nested(ReportConfig, prefix="report-", exclude=("control",))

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
        layer: a ``hidden_states`` index, or ``best``: the layer of ``sweep`` with the highest
            mean full-condition accuracy of ``probe`` for the store's model (ties to the lower).
        probe: ``linear`` or ``mlp``, with the sweep's settings (``linear``, ``mlp``).
        seed: the phrase split (held-out phrasings) and the MLP's initialisation.
        sweep: a sweep folder of the store, or a ``probe run`` folder holding one (``best``).
        device: where the probe is fitted.
    """

    layer: str = option("best", required=True, parse=_argument_error(check_router_layer),
                        metavar="N|best",
                        help="the hidden_states index the router reads, or best: the sweep's "
                        "layer of highest mean full-condition accuracy (needs --sweep)")
    probe: str = option("linear", choices=PROBES, help="the router's probe")
    seed: int = option(42, metavar="SEED",
                       help="the phrase split it is fitted and scored on (and the MLP's init)")
    sweep: str | None = option(
        None, metavar="DIR",
        help="with --layer best: the store's sweep folder, or a probe run folder holding one",
    )
    device: str = option("cpu", parse=parse_device, metavar=_DEVICE_METAVAR,
                         help="where the probe is fitted")
    linear: LinearSettings = nested(LinearSettings)
    mlp: MLPSettings = nested(MLPSettings)

    def __post_init__(self) -> None:
        self.layer = str(self.layer).strip()

    @property
    def fixed_layer(self) -> int | None:
        """The layer asked for, or None for ``best``."""
        return None if self.layer == "best" else int(self.layer)

    def validate(self) -> RouterConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_router_layer(self.layer)
        if self.probe not in PROBES:
            raise ValueError(f"unknown probe {self.probe!r}; expected one of {', '.join(PROBES)}")
        if self.layer == "best" and not self.sweep:
            raise ValueError("layer best reads a sweep: pass --sweep DIR (the store's sweep "
                             "folder, or a probe run folder)")
        if self.layer != "best" and self.sweep:
            raise ValueError(f"--sweep is read only with --layer best (got --layer {self.layer})")
        check_device(self.device)
        self.linear.validate()
        self.mlp.validate()
        return self
