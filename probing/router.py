"""The probe as a router: which class of its concept set (the affordance, on the paper's set) an
(image, instruction) needs, read at one layer.

:func:`fit_router` fits one of the toolkit's probes (:mod:`probing.probes`, the sweep's settings
and standardisation) on the ``full`` states of one layer of a store, on the seed's phrase-split
training rows, scores it on the held-out test phrasings, and writes a self-describing router
folder (``probe router``; ``docs/probing.md``, "Router"). ``--layer best`` chooses the layer on
validation phrasings carved from the training phrasings (:mod:`probing.layer_choice`), so the
test phrasings it is scored on played no part in the choice:

``router.json``          the classes (names and ids, in probability order), the layer,
                         pooling and image transform, the VLA's name, config hash and weights
                         fingerprint (from the store's manifest), the probe and its settings,
                         the phrase-split accuracy and its seed, the split's sizes, the store,
                         how the layer was chosen (``layer_choice``, with its one-line
                         ``summary``), the size and SHA-256 of the weights, and its digest
                         of itself (``record_sha256``, :mod:`probing.record_checks`);
``weights.safetensors``  ``mean`` and ``scale`` (the standardisation), then ``coef`` ``[K, d]``
                         and ``intercept`` ``[K]`` (linear) or ``w1`` ``[d, H]``, ``b1``, ``w2``
                         ``[H, K]``, ``b2`` (MLP);
``run.json``             kind ``probe router``, the :class:`~probing.config.RouterConfig`.

:func:`load_router` reads it back, checked whole: every entry of its JSON type, its seal (an
edited class list, layer or pooling is refused), the weights against their recorded size and
SHA-256, and the tensors those ``router.json`` lists (names and shapes), floating-point and
finite, with a positive ``scale``;
:meth:`Router.check_model` refuses a VLA other than the store's, by its fingerprints; and
:func:`query_states` (:mod:`probing.extract.query`) computes a query's state at the router's
layer with an early exit, so a router answers a query without the layers after its own.

Example:
    >>> import numpy as np
    >>> router = Router(classes=("grasp", "cut"), class_ids=(1, 2), layer=2, pooling="last",
    ...                 image_transform="native", model="tiny", config_hash="c",
    ...                 weights_fingerprint="w", probe="linear", accuracy=1.0, seed=42,
    ...                 weights={"coef": np.eye(2), "intercept": np.zeros(2)})
    >>> router.predict_proba(np.array([[3.0, 0.0], [0.0, 3.0]])).argmax(1)
    array([0, 1])
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from affprobe.device import default_threads, resolve_device, torch_threads
from affprobe.errors import AffprobeError, CorruptFileError
from affprobe.io import atomic_path, read_json, write_json
from affprobe.kinds import PROBE_ROUTER
from affprobe.records import require
from affprobe.runfolder import folder_kind, mark_folder, output_folder
from affprobe.taxonomy import AFFORDANCE_IDS
from affprobe.weights import load_safetensors
from probing.config import RouterConfig
from probing.extract.query import Query, query_states
from probing.layer_choice import choice_summary, choose_layer, validation_masks
from probing.layer_sweep import make_splits
from probing.probes.linear import fit_linear_stack
from probing.probes.mlp import fit_mlp_stack
from probing.record_checks import SEAL_KEY, check_seal, check_types, seal
from probing.store import Store, check_record, file_record, memmap_states, open_store
from probing.transforms import canonical_name
from probing.vocab import POOLS, PROBES
from prompts.splits import class_names, label_ids

__all__ = ["ModelMismatchError", "Router", "choose_layer", "fit_router", "load_router",
           "query_states", "save_router"]

ROUTER_FILE = "router.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT_VERSION = 1
#: The tensors of each probe kind, after ``mean`` and ``scale``.
PROBE_TENSORS: dict[str, tuple[str, ...]] = {
    "linear": ("coef", "intercept"),
    "mlp": ("w1", "b1", "w2", "b2"),
}
#: The manifest entries a store needs for a router.
STORE_KEYS: tuple[str, ...] = ("model", "config_hash", "weights_fingerprint", "pooling")
#: The JSON type of each entry of ``router.json`` that :func:`load_router` reads.
RECORD_TYPES: dict[str, type | tuple[type, ...]] = {
    "format": int, "classes": list, "class_ids": list, "layer": int, "pooling": str,
    "image_transform": str, "model": str, "config_hash": str, "weights_fingerprint": str,
    "probe": str, "accuracy": float, "seed": int, "settings": dict, "tensors": dict,
    "files": dict, "hidden_size": int, "standardised": bool,
}
_REFIT = "fit it again with probe router"


class ModelMismatchError(AffprobeError, ValueError):
    """The VLA given to a router is not the one its store was extracted from."""


def _softmax(logits: np.ndarray) -> np.ndarray:
    logits = logits - logits.max(1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(1, keepdims=True)


@dataclass
class Router:
    """A fitted router, self-describing.

    Attributes:
        classes: the class names of the store's label (its concept set), in probability order;
            class_ids: their ids (an affordance's taxonomy id, 1..7, where every class is one:
            :attr:`routes_affordances`).
        layer: the ``hidden_states`` index it reads; pooling: ``last`` or ``mean``.
        image_transform: the store's image transform (:mod:`probing.transforms`).
        model, config_hash, weights_fingerprint: the VLA the store came from (its manifest).
        probe: ``linear`` or ``mlp``.
        accuracy, seed: the phrase-split test accuracy of these weights, and its seed.
        weights: ``coef`` ``[K, d]`` and ``intercept`` ``[K]`` (linear), or ``w1`` ``[d, H]``,
            ``b1`` ``[H]``, ``w2`` ``[H, K]``, ``b2`` ``[K]`` (MLP), on standardised states.
        mean, scale: the standardisation ``(x - mean) / scale`` (None: none, the weights read
            raw states).
        settings: the probe's hyper-parameters; details: what else ``router.json`` records
            (split sizes, the store, how the layer was chosen).
        path: the folder it was loaded from (None: built in memory).
    """

    classes: tuple[str, ...]
    class_ids: tuple[int, ...]
    layer: int
    pooling: str
    image_transform: str
    model: str
    config_hash: str
    weights_fingerprint: str
    probe: str
    accuracy: float
    seed: int
    weights: Mapping[str, np.ndarray] = field(default_factory=dict)
    mean: np.ndarray | None = None
    scale: np.ndarray | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self) -> None:
        self.classes = tuple(str(c) for c in self.classes)
        self.class_ids = tuple(int(i) for i in self.class_ids)
        self.layer, self.seed, self.accuracy = int(self.layer), int(self.seed), float(self.accuracy)
        self.image_transform = canonical_name(str(self.image_transform))
        self.weights = {k: np.asarray(v) for k, v in self.weights.items()}
        self._check()

    @property
    def routes_affordances(self) -> bool:
        """Whether every class is an affordance of the taxonomy under its id, so the
        segmentation decoder has a map for the routed class."""
        return all(AFFORDANCE_IDS.get(n) == i
                   for n, i in zip(self.classes, self.class_ids, strict=True))

    def _check(self) -> None:
        where = f"router {self.path}" if self.path else "router"
        if len(self.classes) != len(self.class_ids) or len(self.classes) < 2:
            raise ValueError(f"{where}: {len(self.classes)} class names for "
                             f"{len(self.class_ids)} ids; expected matching lists of 2 or more")
        if len(set(self.classes)) != len(self.classes) or \
                len(set(self.class_ids)) != len(self.class_ids):
            raise ValueError(f"{where}: class names {list(self.classes)} or ids "
                             f"{list(self.class_ids)} repeat; expected distinct ones")
        if self.probe not in PROBES:
            raise ValueError(f"{where}: unknown probe {self.probe!r}; expected one of "
                             f"{', '.join(PROBES)}")
        if self.pooling not in POOLS:
            raise ValueError(f"{where}: unknown pooling {self.pooling!r}; expected one of "
                             f"{', '.join(POOLS)}")
        names = PROBE_TENSORS[self.probe]
        missing = [n for n in names if n not in self.weights]
        if missing:
            raise ValueError(f"{where}: a {self.probe} router needs the weights {list(names)}; "
                             f"missing {missing}")
        K, d = len(self.classes), self.hidden_size
        w = self.weights
        if self.probe == "linear":
            shapes = {"coef": (K, d), "intercept": (K,)}
        else:
            H = w["w1"].shape[-1]
            shapes = {"w1": (d, H), "b1": (H,), "w2": (H, K), "b2": (K,)}
        if (self.mean is None) != (self.scale is None):
            raise ValueError(f"{where}: give both mean and scale, or neither")
        if self.mean is not None:
            self.mean, self.scale = np.asarray(self.mean), np.asarray(self.scale)
            shapes.update(mean=(d,), scale=(d,))
        tensors = {**w, "mean": self.mean, "scale": self.scale}
        for name, shape in shapes.items():
            if tensors[name].shape != shape:
                raise ValueError(f"{where}: {name} has shape {tensors[name].shape}; expected "
                                 f"{shape} for {K} classes and {d} features")
        self._check_values({name: tensors[name] for name in shapes})

    def _check_values(self, tensors: Mapping[str, np.ndarray]) -> None:
        """Floating-point, finite weights and a positive scale: anything else would give NaN or
        meaningless probabilities."""
        where = f"{self.path / WEIGHTS_FILE}" if self.path else "router"
        fix = f"; {_REFIT}" if self.path else ""
        for name, tensor in tensors.items():
            if not np.issubdtype(tensor.dtype, np.floating):
                raise ValueError(f"{where}: {name} has dtype {tensor.dtype}; expected "
                                 f"floating-point weights{fix}")
            if not np.isfinite(tensor).all():
                raise ValueError(f"{where}: {name} holds NaN or infinite values{fix}")
        if self.scale is not None and not (self.scale > 0).all():
            bad = float(self.scale[~(self.scale > 0)][0])
            raise ValueError(f"{where}: scale holds {bad:g}; expected every entry > 0 (the "
                             f"standardisation divides by it){fix}")

    @property
    def hidden_size(self) -> int:
        """``d``, the width of the states it reads."""
        w = self.weights
        return int(w["coef"].shape[-1] if self.probe == "linear" else w["w1"].shape[0])

    def decision_function(self, states: Any) -> np.ndarray:
        """Logits ``[N, K]`` (float64) of states ``[N, d]``."""
        x = np.asarray(states, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.hidden_size:
            raise ValueError(f"states have shape {x.shape}; the router reads [N, "
                             f"{self.hidden_size}] (layer {self.layer} of {self.model})")
        if self.mean is not None:
            x = (x - self.mean.astype(np.float64)) / self.scale.astype(np.float64)
        w = {k: v.astype(np.float64) for k, v in self.weights.items()}
        if self.probe == "linear":
            return x @ w["coef"].T + w["intercept"]
        return np.maximum(x @ w["w1"] + w["b1"], 0.0) @ w["w2"] + w["b2"]

    def predict_proba(self, states: Any) -> np.ndarray:
        """Class probabilities ``[N, K]`` (float64, rows sum to 1) of states ``[N, d]``."""
        return _softmax(self.decision_function(states))

    def predict(self, states: Any) -> np.ndarray:
        """The routed class ids ``[N]`` (ties to the first class)."""
        return np.asarray(self.class_ids)[self.decision_function(states).argmax(1)]

    def check_model(self, loaded: Any) -> None:
        """Refuse a loaded VLA whose config hash or weights fingerprint differs from those of
        the model the router's store was extracted from (``ModelMismatchError``, naming both)."""
        ours = (self.config_hash, self.weights_fingerprint)
        theirs = (loaded.config_hash, loaded.weights_fingerprint)
        if ours == theirs:
            return
        differs = "weights fingerprint" if ours[1] != theirs[1] else "config hash"
        raise ModelMismatchError(
            f"{self.path or 'the router'} was fitted on states of {self.model!r} (weights "
            f"fingerprint {self.weights_fingerprint}, config hash {self.config_hash}), but the VLA "
            f"{loaded.name!r} at {loaded.path} has weights fingerprint {theirs[1]}, config hash "
            f"{theirs[0]} (its {differs} differs); load the VLA the router's store was "
            "extracted from, or extract a store of this VLA (probe extract) and fit a router on "
            "it (probe router)"
        )

    def route(self, loaded: Any, queries: Sequence[Query], batch_size: int = 8) -> np.ndarray:
        """Class probabilities ``[N, K]`` of ``(image, instruction)`` queries: the VLA checked
        (:meth:`check_model`), run to the router's layer (:func:`query_states`), the probe."""
        self.check_model(loaded)
        states = query_states(loaded, queries, self.layer, self.pooling,
                              image_transform=self.image_transform, batch_size=batch_size)
        return self.predict_proba(states)

    def describe(self) -> str:
        """One line: the folder, the probe, the VLA and layer, what the layer was chosen on and
        the accuracy on what (``layer_choice["summary"]``; what ``probe router`` prints)."""
        summary = self.details.get("layer_choice", {}).get("summary") or (
            f"accuracy {self.accuracy:.3f} on the test phrasings (seed {self.seed})")
        return (f"{self.path}: {self.probe} router of {self.model} at layer {self.layer}, "
                f"{len(self.classes)} classes: {summary}")

    def tensors(self) -> dict[str, np.ndarray]:
        """What ``weights.safetensors`` holds."""
        standard = {} if self.mean is None else {"mean": self.mean, "scale": self.scale}
        return {**standard, **{k: self.weights[k] for k in PROBE_TENSORS[self.probe]}}

    def record(self) -> dict[str, Any]:
        """What ``router.json`` holds, but the weights' file record."""
        fields = [f.name for f in dataclasses.fields(self)
                  if f.name not in ("weights", "mean", "scale", "details", "path")]
        out = {"format": FORMAT_VERSION, **{k: getattr(self, k) for k in fields}}
        out["hidden_size"] = self.hidden_size
        out["standardised"] = self.mean is not None
        out["tensors"] = {k: list(v.shape) for k, v in self.tensors().items()}
        return {**out, **self.details}


# --- Writing and reading the folder -------------------------------------------------------


def _write(router: Router, folder: Path) -> Path:
    """``weights.safetensors``, then ``router.json`` (the folder is a router once it exists)."""
    from safetensors.numpy import save_file

    with atomic_path(folder / WEIGHTS_FILE) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in router.tensors().items()}, str(tmp))
    record = {**router.record(), "files": {WEIGHTS_FILE: file_record(folder / WEIGHTS_FILE)}}
    write_json(folder / ROUTER_FILE, seal(record))
    router.path = folder
    return folder


def save_router(router: Router, out: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a router built in memory (e.g. with weights set by hand) as a router folder;
    ``overwrite`` replaces a router already in ``out`` (else such a folder is refused)."""
    with output_folder(out, PROBE_ROUTER, overwrite=overwrite) as folder:
        mark_folder(folder, PROBE_ROUTER, {"source": "save_router: a router built in memory"},
                    model=router.model)
        return _write(router, folder)


def load_router(folder: str | os.PathLike[str]) -> Router:
    """Read a router folder, checked whole (:func:`read_record`, then the weights against the
    size and SHA-256 ``router.json`` records, the tensors it lists and their values). Errors
    name the file and what to do."""
    folder = Path(folder)
    file = folder / ROUTER_FILE
    if not file.is_file():
        kind = folder_kind(folder) if folder.is_dir() else None
        made = f" (it was made by `{kind}`)" if kind and kind != PROBE_ROUTER else ""
        raise FileNotFoundError(f"{file} is missing: {folder} is not a router folder{made}; "
                                "make one with probe router")
    record = read_record(file)
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"{weights} is missing; {_REFIT}")
    check_record(weights, file_record(weights), record["files"][WEIGHTS_FILE], file, _REFIT)
    tensors = load_safetensors(weights, fix=_REFIT, framework="numpy")
    listed = {k: tuple(v) for k, v in record["tensors"].items()}
    found = {k: tuple(v.shape) for k, v in tensors.items()}
    if found != listed:
        raise CorruptFileError(f"{weights} holds the tensors {found}; {file} lists {listed}; "
                               f"{_REFIT}")
    names = _field_names()
    known = {*names, "format", "hidden_size", "standardised", "tensors", "files", SEAL_KEY}
    return Router(
        **{k: record[k] for k in names},
        weights={k: v for k, v in tensors.items() if k not in ("mean", "scale")},
        mean=tensors.get("mean"),
        scale=tensors.get("scale"),
        details={k: v for k, v in record.items() if k not in known},
        path=folder,
    )


def _field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(Router)
            if f.name not in ("weights", "mean", "scale", "details", "path")]


def read_record(file: Path) -> dict[str, Any]:
    """``router.json`` checked whole: every entry :func:`load_router` reads present and of its
    JSON type (:data:`RECORD_TYPES`), the class names and ids strings and whole numbers, the
    weights' file record, and its seal (``record_sha256``): an edited class list, layer or
    pooling is refused. ``CorruptFileError`` names the file and the entry."""
    record = read_json(file, fix=_REFIT)
    check_types(record, RECORD_TYPES, file, fix=_REFIT,
                required=(*_field_names(), "tensors", "files"),
                each={"classes": str, "class_ids": int, "tensors": list})
    for name in record["tensors"]:
        require(record, ("tensors", name), list, file, fix=_REFIT, each=int,
                interval="[0, inf)")
    check_types(record, {WEIGHTS_FILE: dict}, file, fix=_REFIT, required=(WEIGHTS_FILE,),
                at=("files",))
    check_seal(record, file, fix=_REFIT)
    return record


# --- Fitting ------------------------------------------------------------------------------


def _store_entries(store: Store) -> dict[str, Any]:
    missing = [k for k in STORE_KEYS if k not in store.manifest]
    if missing:
        raise ValueError(f"{store.path}/manifest.json records no {', '.join(missing)}: a router "
                         "needs the VLA's fingerprints and pooling; extract the "
                         "store with probe extract")
    if "full" not in store.conditions:
        raise ValueError(f"store {store.path} has no full condition (it has "
                         f"{', '.join(store.conditions)}); a router is fitted on full")
    entries = {k: store.manifest[k] for k in STORE_KEYS}
    # a store that records no transform was extracted before transforms existed: native images
    transform = store.manifest.get("image_transform", "native")
    entries["image_transform"] = transform["name"] if isinstance(transform, dict) else transform
    return entries


@dataclass
class _RouterFit:
    """What the steps of one router fit share: the settings, the store and what it gives (its
    manifest entries, the layer and how it was chosen, the labels and the phrase split)."""

    config: RouterConfig
    store: Store
    entries: dict[str, Any]
    layer: int | None  # None until chosen (``best``)
    num_states: int
    classes: np.ndarray  # the label ids, sorted; label k means classes[k]
    ids: np.ndarray  # [N] label ids
    y: np.ndarray  # [N] labels 0..K-1
    train: np.ndarray  # [1, N] bool
    test: np.ndarray  # [1, N] bool
    choice: dict[str, Any] = field(default_factory=dict)


def fit_router(
    store: str | os.PathLike[str] | Store,
    out: str | os.PathLike[str],
    config: RouterConfig | None = None,
    *,
    overwrite: bool = False,
) -> Router:
    """Fit a router on ``store`` (its ``full`` states at ``config.layer``, or at the layer
    :func:`~probing.layer_choice.choose_layer` picks on validation phrasings for ``best``) and
    write it to ``out`` (new, empty, or with ``overwrite`` a ``probe router`` folder, whose
    router it replaces); returns the fitted router.

    The store's files are verified (sizes and SHA-256) before anything is fitted, and the
    folder's records (``run.json``, the weights, ``router.json``) are written only once the
    router is fitted and scored: a failure leaves a router folder as it was.
    """
    config = (config or RouterConfig()).validate()
    fit = _plan_fit(store if isinstance(store, Store) else open_store(store), config)
    with output_folder(out, PROBE_ROUTER, overwrite=overwrite) as folder:
        fit.store.verify(["full"])
        with torch_threads(default_threads(resolve_device(config.device),
                                           int(fit.entries["hidden_size"]), few_cores=True)):
            if fit.layer is None:
                _choose(fit)
            X = _layer_states(fit)
            router = _fit_probe(fit, X)
        _score(router, fit, X)
        mark_folder(folder, PROBE_ROUTER, asdict(config), store=str(fit.store.path),
                    layer=config.layer)
        _write(router, folder)
        return router


def _plan_fit(store: Store, config: RouterConfig) -> _RouterFit:
    """The given layer checked against the store, the labels and the split, before any folder."""
    entries = _store_entries(store)
    shape = memmap_states(store.states_file("full")).shape
    num_states = int(shape[1])
    entries["hidden_size"] = int(shape[2])
    layer = config.fixed_layer
    if layer is not None and not 0 <= layer < num_states:
        raise ValueError(f"layer {layer} is out of range: store {store.path} has hidden states "
                         f"0..{num_states - 1} (0 = embeddings)")
    ids = label_ids(store.index)
    classes = np.unique(ids)
    y = np.searchsorted(classes, ids)
    train, test = make_splits(store.index, [config.seed], "phrase", classes,
                              config.held_out_groups)
    if layer is None:  # fail on a bad validation split before the folder opens
        validation_masks(store.index, train[0], config.validation_phrasings,
                         config.validation_seeds)
    return _RouterFit(config, store, entries, layer, num_states, classes, ids, y, train, test)


def _choose(fit: _RouterFit) -> None:
    """``best``: the layer of highest validation accuracy, on the training phrasings alone."""
    states_file = fit.store.states_file("full")
    states = memmap_states(states_file, mode="c")
    if not np.isfinite(states).all():
        raise ValueError(f"{states_file} has NaN or infinite states; re-extract this store")
    device = resolve_device(fit.config.device)
    X = torch.from_numpy(states).permute(1, 0, 2).to(device)  # [L + 1, N, d]
    fit.choice = choose_layer(X, fit.y, fit.train[0], fit.store.index, fit.config,
                              list(range(fit.num_states)))
    fit.layer = fit.choice["layer"]


def _layer_states(fit: _RouterFit) -> np.ndarray:
    """The ``full`` states ``[N, d]`` at the router's layer (the store verified before)."""
    states_file = fit.store.states_file("full")
    X = np.array(memmap_states(states_file)[:, fit.layer], dtype=np.float32)
    if not np.isfinite(X).all():
        raise ValueError(f"{states_file} has NaN or infinite states at layer {fit.layer}; "
                         "re-extract this store")
    return X


def _fit_probe(fit: _RouterFit, X: np.ndarray) -> Router:
    """The probe fitted on the seed's training rows, as a router (not yet scored)."""
    config = fit.config
    device = resolve_device(config.device)
    Xt = torch.from_numpy(X)[None].to(device)
    yt, tt = torch.from_numpy(fit.y).to(device), torch.from_numpy(fit.train).to(device)
    n_classes = len(fit.classes)
    if config.probe == "linear":
        settings = asdict(config.linear)
        stack = fit_linear_stack(Xt, yt, tt, n_classes, config.linear)
        weights = {"coef": stack.coef, "intercept": stack.intercept}
    else:
        settings = asdict(config.mlp)
        stack = fit_mlp_stack(Xt, yt, tt, n_classes, config.mlp, seeds=[config.seed],
                              layer_ids=[fit.layer])
        weights = {"w1": stack.w1, "b1": stack.b1, "w2": stack.w2, "b2": stack.b2}
    entries = fit.entries
    return Router(
        classes=tuple(class_names(fit.store.index)[int(c)] for c in fit.classes),
        class_ids=tuple(int(c) for c in fit.classes),
        layer=fit.layer,
        pooling=entries["pooling"],
        image_transform=entries["image_transform"],
        model=entries["model"],
        config_hash=entries["config_hash"],
        weights_fingerprint=entries["weights_fingerprint"],
        probe=config.probe,
        accuracy=0.0,
        seed=config.seed,
        weights={k: v[0, 0].cpu().numpy() for k, v in weights.items()},
        mean=stack.mean[0, 0].cpu().numpy(),
        scale=stack.scale[0, 0].cpu().numpy(),
        settings=settings,
    )


def _score(router: Router, fit: _RouterFit, X: np.ndarray) -> None:
    """The router's accuracy on the held-out test phrasings, and what else ``router.json``
    records (``layer_choice["summary"]``: what was chosen on what)."""
    config, store, test = fit.config, fit.store, fit.test
    router.accuracy = float(np.mean(router.predict(X[test[0]]) == fit.ids[test[0]]))
    choice = fit.choice or {"layer": fit.layer, "rule": "given (--layer)"}
    choice["summary"] = choice_summary(choice, router.accuracy, config.seed)
    router.details = {
        "condition": "full",
        "split": {"kind": "phrase", "seed": config.seed, "n_train": int(fit.train[0].sum()),
                  "n_test": int(test[0].sum())},
        "store": {"path": str(store.path.resolve()), "record_sha256": store.digest,
                  "num_layers": fit.num_states,
                  **{k: store.manifest.get(k) for k in ("prompt_set_hash", "image_set_hash")}},
        "layer_choice": choice,
    }
