"""``probe causal``'s config: which store, which layers, which interventions, which readouts.

Every field declares its flag (``affprobe.config.option``); ``probe causal`` generates its flags
from :class:`CausalConfig` and writes the config into the output folder's ``run.json``.

Example:
    >>> CausalConfig(store="runs/tiny", layers="1,3", methods=("leace",)).validate().controls
    10
    >>> CausalConfig(store="runs/tiny", methods=("ablate",)).validate()
    Traceback (most recent call last):
    ...
    ValueError: unknown method(s) ['ablate']; expected any of leace, patch
    >>> CausalConfig(store="runs/tiny", controls=0).validate()
    Traceback (most recent call last):
    ...
    ValueError: --controls: expected a number in [1, inf), got 0
"""

from __future__ import annotations

from dataclasses import dataclass

from affprobe.config import check_numbers, device_option, dtype_option, nested, option
from affprobe.device import check_device, check_dtype
from probing.config import LAYER_SPEC_HELP, check_layer_spec, held_out_option
from probing.flags import MODEL_METAVAR
from probing.probes.settings import LinearSettings

#: The interventions: LEACE concept erasure, and interchange intervention (activation patching).
METHODS: tuple[str, ...] = ("leace", "patch")
#: Where an erasure applies: the last prompt token, or every prompt token.
POSITIONS: tuple[str, ...] = ("last", "prompt")
#: The next-token distribution read: ``fast`` (Psi0's FAST action tokens), ``all`` (the whole
#: vocabulary), ``auto`` (``fast`` for a model whose vocabulary has them, else ``all``).
VOCABS: tuple[str, ...] = ("auto", "all", "fast")
#: The conditions an intervention runs on (an input with an instruction).
CAUSAL_CONDITIONS: tuple[str, ...] = ("full", "instruction_only", "mismatched")


@dataclass
class CausalConfig:
    """What ``probe causal`` does; written to its ``run.json``.

    Attributes:
        store: the activation store (``pooling`` last) whose training rows fit the erasers and
            whose model is run.
        layers: the ``hidden_states`` entries intervened on (0 = embeddings).
        model, checkpoint: the model (default: the store's own, from its manifest); it must be
            the one the store was extracted from (same config hash and weights fingerprint).
        methods: ``leace`` and/or ``patch``.
        positions: ``last`` (the last prompt token) or ``prompt`` (every prompt token) for the
            erasure; patching always replaces the last prompt token's state.
        condition: the store's condition fitted on and run.
        seeds: one phrase split per seed, as the sweep's (the erasers are fitted on its training
            rows, the readouts taken on its test rows).
        controls: random-subspace erasures of the eraser's rank per (layer, seed).
        vocab: the next-token distribution read (:data:`VOCABS`).
        router: a router folder (``probe router``) whose routed class is read too.
        refit: also refit the probes on the erased run's states (amnesic probing).
        constrain_trace: concept-erasure's ``constrain_cov_trace`` (mixes the LEACE projection
            with an orthogonal one where it would increase the states' variance; the
            guarantee then holds only approximately).
        save_states: write each erased run's states as a store (``states/``).
        batch_size: inputs per forward pass (None: the store's extraction batch size).
        threads: torch CPU threads (None: :func:`affprobe.device.default_threads`).
        dtype, device: how the model runs.
        resume: continue a partial run in the output folder (finished (layer, seed) chunks).
        linear: the linear probe's settings (the sweep's ``--linear-*`` flags).
    """

    store: str | None = option(None, required=True, metavar="DIR",
                               help="the activation store (pooling last) the erasers are fitted on")
    layers: str = option("all", required=True, metavar="SPEC",
                         help=f"the hidden_states entries intervened on: {LAYER_SPEC_HELP}")
    model: str | None = option(
        None, metavar=MODEL_METAVAR,
        help="the store's model (default: the one its manifest names); it must be the model the "
        "store was extracted from")
    checkpoint: str | None = option(None, metavar="PATH", help="read --model from this folder")
    methods: tuple[str, ...] = option(
        METHODS, flag="method", metavar="LIST",
        help="leace (concept erasure) and/or patch (interchange intervention)")
    positions: str = option(
        "last", choices=POSITIONS,
        help="erase at the last prompt token or at every prompt token (patching: always last)")
    condition: str = option("full", choices=CAUSAL_CONDITIONS,
                            help="the store's condition the erasers are fitted on and run")
    seeds: tuple[int, ...] = option(
        (41, 42, 43), metavar="LIST", interval="[0, inf)",
        help="one phrase split per seed, the sweep's: erasers fitted on its training rows, "
        "readouts on its test rows")
    held_out_groups: int = held_out_option()
    controls: int = option(10, metavar="N", interval="[1, inf)",
                           help="random-subspace erasures of the same rank per layer and seed")
    vocab: str = option(
        "auto", choices=VOCABS,
        help="the next-token distribution read: fast (Psi0's FAST action tokens), all (the "
        "whole vocabulary), auto (fast where the model has them)")
    router: str | None = option(None, metavar="DIR",
                                help="a router folder (probe router): also read its routing")
    refit: bool = option(True, help="also refit the probes on the erased run's states")
    constrain_trace: bool = option(
        False, help="concept-erasure's constrain_cov_trace (the LEACE guarantee then holds "
        "only approximately)")
    save_states: bool = option(False, help="write each erased run's states as a store")
    batch_size: int | None = option(
        None, metavar="N", interval="[1, inf)",
        help="inputs per forward pass (default: the store's extraction batch size)")
    threads: int | None = option(
        None, metavar="N", interval="[1, inf)",
        help="torch CPU threads (default: one on CPU for hidden size < 512 or on 2 cores or "
        "fewer, else torch's)")
    dtype: str = dtype_option("the model's dtype")
    device: str = device_option("where the model runs and the probes are fitted")
    resume: bool = option(True, help="continue a partial run in the output folder")
    linear: LinearSettings = nested(LinearSettings)

    def __post_init__(self) -> None:
        self.methods = tuple(self.methods)
        self.seeds = tuple(int(s) for s in self.seeds)

    def validate(self) -> CausalConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        if not self.store:
            raise ValueError("no activation store given (store)")
        check_layer_spec(self.layers)
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"unknown method(s) {bad}; expected any of {', '.join(METHODS)}")
        for name, value, allowed in (("positions", self.positions, POSITIONS),
                                     ("vocab", self.vocab, VOCABS),
                                     ("condition", self.condition, CAUSAL_CONDITIONS)):
            if value not in allowed:
                raise ValueError(f"unknown {name} {value!r}; expected one of "
                                 f"{', '.join(allowed)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {list(self.seeds)}")
        check_device(self.device)
        check_dtype(self.dtype)
        self.linear.validate()
        return self
