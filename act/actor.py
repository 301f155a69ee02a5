"""One instruction to a grasp packet: a VLA state routes to an affordance, the decoder says where.

:class:`Actor` joins the three parts (the paper's Sec. 7.1 router and Eq. 2 packet):

1. the VLA runs on (image, instruction) only up to the router's layer
   (:func:`probing.router.query_states`, the early exit), with the router's pooling and image
   transform, so the state is the one the router was fitted on;
2. the router (:class:`probing.router.Router`) turns that state into a probability per
   affordance class; the routed class is the most probable one;
3. the decoder of a ``segment train`` run predicts its seven maps and the normal field on the
   image, once (any image size: :func:`segmentation.predict.predict_maps`, ``auto`` fit);
4. the maps collapse into the grasp packet of the routed class and of the next ``top_k - 1``
   classes (:func:`segmentation.grasp.grasp_packet`): the 2-D contact point, the 3-D point when
   depth is given (with the given intrinsics, else Kinect v1 scaled to the image when it is
   4:3; another aspect would make them anisotropic, so the point is left out and
   ``point_note`` says why: :func:`segmentation.grasp.default_camera`), the normal.

A router fitted on another VLA (another config hash or weights fingerprint) is refused before
anything runs. Example (the tiny models; ``act_router`` and ``act_segmenter`` are test fixtures)::

    actor = Actor.load(vla="tiny", router="runs/router", segmenter="runs/seed42")
    result = actor.act("mug.png", "Pour me some coffee.", depth="mug_depth.png")
    result.routed, result.packets[0].pixel, result.packets[0].normal
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from act.config import check_intrinsics
from act.overlay import ActOverlay, render_act_overlay
from affprobe.config import Interval
from affprobe.images import read_depth_file, read_rgb
from affprobe.io import sha256_file, sha256_json, to_jsonable
from affprobe.taxonomy import AFFORDANCES
from probing.models import load_model
from probing.router import ROUTER_FILE, WEIGHTS_FILE, load_router, query_states
from segmentation.checkpoint import load_run, read_run_config
from segmentation.config import DEFAULT_TAU, TAU_INTERVAL
from segmentation.grasp import default_camera, grasp_packet, intrinsics_tuple
from segmentation.predict import predict_maps, resolve_fit, run_frame_size

#: The stages ``timings`` reports, in order (seconds each; ``total`` is their sum).
STAGES = ("vla", "router", "decoder", "packet")

ImageLike = Any  # a path, a PIL image or an RGB uint8 array [H, W, 3]


@dataclass(frozen=True)
class Query:
    """One question: an image (path, PIL image or RGB array), an instruction, optional depth
    (a uint16 millimetre PNG, a float ``.npy`` in metres, or a float array in metres)."""

    image: ImageLike
    instruction: str
    depth: Any = None


@dataclass
class ActResult:
    """The answer to one :class:`Query`."""

    instruction: str
    image: str | None  # the image's path, when it was given as one
    depth: str | None
    probabilities: dict[str, float]  # per router class, in the router's order
    routed: str  # the most probable class
    routed_id: int
    ranked: list[str]  # the top-k classes, most probable first
    packets: list[Any]  # GraspPacket of each ranked class (packets[0]: the routed class)
    layer: int
    intrinsics: tuple[float, float, float, float]
    intrinsics_source: str
    fit: str
    window: tuple[int, int, int]  # x0, y0, side of the square the decoder saw
    timings: dict[str, float] = field(default_factory=dict)
    prediction: Any = None  # segmentation.predict.Prediction (full-frame maps; not in JSON)
    point_note: str | None = None  # why the packets found with depth have no 3-D point
    route_note: str | None = None  # why there are no packets: a router of other classes

    @property
    def packet(self) -> Any:
        """The grasp packet of the routed class (None for a route alone)."""
        return self.packets[0] if self.packets else None

    def as_dict(self) -> dict[str, Any]:
        x0, y0, side = self.window
        return {
            "instruction": self.instruction,
            "image": self.image,
            "depth": self.depth,
            "probabilities": dict(self.probabilities),
            "routed": self.routed,
            "routed_id": self.routed_id,
            "top_k": list(self.ranked),
            "packets": [{**p.as_dict(), "point_note": self._point_note(p)}
                        for p in self.packets],
            "layer": self.layer,
            "intrinsics": list(self.intrinsics),
            "intrinsics_source": self.intrinsics_source,
            "fit": self.fit,
            "window": {"x0": x0, "y0": y0, "side": side},
            "timings": dict(self.timings),
            **({"route_note": self.route_note} if self.route_note else {}),
        }

    def _point_note(self, packet: Any) -> str | None:
        return self.point_note if packet.found and packet.point is None else None

    def summary(self) -> str:
        """A few lines for the terminal: the routed class, its probability and its packet."""
        probs = ", ".join(f"{c} {p:.2f}" for c, p in
                          sorted(self.probabilities.items(), key=lambda kv: -kv[1])[:3])
        lines = [f"{self.instruction!r} -> {self.routed} (layer {self.layer}; {probs})"]
        for packet in self.packets:
            if not packet.found:
                lines.append(f"  {packet.task}: {packet.message}")
                continue
            point = "" if packet.point is None else \
                " point " + "(" + ", ".join(f"{x:.3f}" for x in packet.point) + ") m"
            normal = "" if packet.normal is None else \
                " normal (" + ", ".join(f"{x:+.2f}" for x in packet.normal) + ")"
            lines.append(f"  {packet.task}: pixel {packet.pixel}{point}{normal}")
            if self._point_note(packet):
                lines.append(f"    no 3-D point: {self._point_note(packet)}")
        if self.route_note:
            lines.append(f"  {self.route_note}")
        lines.append("  " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in self.timings.items()))
        return "\n".join(lines)


def _rgb(image: ImageLike) -> tuple[np.ndarray, str | None]:
    if isinstance(image, (str, os.PathLike)):
        return read_rgb(image), str(image)
    rgb = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"image: expected an RGB uint8 array [H, W, 3], got {rgb.dtype} "
                         f"{list(rgb.shape)}")
    return rgb, None


def _depth(depth: Any, shape: tuple[int, int], image: str | None) -> tuple[np.ndarray | None,
                                                                            str | None]:
    if depth is None:
        return None, None
    name = str(depth) if isinstance(depth, (str, os.PathLike)) else None
    values = read_depth_file(depth) if name is not None else np.asarray(depth, np.float32)
    if values.shape != shape:
        raise ValueError(f"depth {name or 'array'} is {values.shape[1]}x{values.shape[0]} but "
                         f"image {image or 'array'} is {shape[1]}x{shape[0]}; expected a depth "
                         "map of the image's size")
    return values, name


def router_record(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """What identifies a ``probe router`` folder by content: the SHA-256 of its ``router.json``
    (which records the VLA it was fitted on) and of its weights."""

    folder = Path(folder)
    weights = folder / WEIGHTS_FILE
    return {"folder": str(folder), "sha256": sha256_file(folder / ROUTER_FILE),
            "weights_sha256": sha256_file(weights) if weights.is_file() else None}


def segmenter_record(folder: str | os.PathLike[str], which: str = "best") -> dict[str, Any]:
    """What identifies a ``segment train`` run: its folder, weights digest and config hash."""

    config, _ = read_run_config(folder)
    weights = Path(folder) / f"{which}.safetensors"
    return {"folder": str(folder), "weights": weights.name,
            "weights_sha256": sha256_file(weights) if weights.is_file() else None,
            "config_hash": sha256_json(config), "arch": config.arch,
            "backbone": config.backbone, "crop": config.crop, "size": config.size}


class Actor:
    """A VLA, a router fitted on it, and a segmentation decoder, answering instructions.

    Build it with :meth:`load` (from a ``--vla`` value, a router folder and a run folder) or
    from parts already in memory: ``Actor(loaded, router, decoder, train_config)``.

    Args:
        loaded: the VLA (:class:`probing.models.LoadedModel`); checked against ``router``.
        router: a :class:`probing.router.Router` (or anything with its attributes).
        decoder: the segmentation model, in eval mode, on ``loaded``'s device.
        train_config: the decoder's :class:`segmentation.config.TrainConfig` (crop, size).
        tau: the packets' mask threshold (Eq. 2).
        fit: the decoder's window (``auto``, ``crop``, ``square``; see
            :mod:`segmentation.predict`).
        batch_size: the VLA's batch in :meth:`act_many`.
        models: what identifies the three parts in the outputs (filled by :meth:`load`).
    """

    def __init__(self, loaded: Any, router: Any, decoder: Any, train_config: Any, *,
                 tau: float | None = None, fit: str = "auto", batch_size: int = 8,
                 models: dict[str, Any] | None = None) -> None:
        router.check_model(loaded)
        self.loaded, self.router, self.decoder, self.train_config = (loaded, router, decoder,
                                                                     train_config)
        self.tau = DEFAULT_TAU if tau is None else float(tau)
        if self.tau not in Interval.parse(TAU_INTERVAL):
            raise ValueError(f"tau: expected a number in {TAU_INTERVAL}, got {tau}")
        self.fit = fit
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected a whole number >= 1, got {batch_size}")
        self.frame_hw = run_frame_size(train_config)
        self.models = models if models is not None else self._models(None, None)

    @classmethod
    def load(cls, vla: str | os.PathLike[str], router: str | os.PathLike[str],
             segmenter: str | os.PathLike[str], *, checkpoint: str | None = None,
             device: str = "auto", dtype: str = "auto", weights: str = "best",
             allow_download: bool = False, **settings: Any) -> Actor:
        """Load the three parts: the router and the run's config are read (and the router
        checked against the VLA) before the decoder loads."""

        fitted = load_router(router)
        read_run_config(segmenter)  # a folder that is not a training run: one error, early
        loaded = load_model(vla, checkpoint, dtype=dtype, device=device,
                            allow_download=allow_download)
        decoder, train_config = load_run(segmenter, loaded.device, weights)
        actor = cls(loaded, fitted, decoder, train_config, **settings)
        actor.models = actor._models(router, segmenter, weights)
        return actor

    def _models(self, router: Any, segmenter: Any, weights: str = "best") -> dict[str, Any]:
        r = self.router
        return to_jsonable({
            "vla": {"name": self.loaded.name, "path": str(self.loaded.path),
                    "config_hash": self.loaded.config_hash,
                    "weights_fingerprint": self.loaded.weights_fingerprint},
            "router": {**(router_record(router) if router is not None else {"folder": None}),
                       "layer": r.layer, "probe": r.probe, "pooling": r.pooling,
                       "image_transform": r.image_transform, "classes": list(r.classes),
                       "accuracy": r.accuracy, "seed": r.seed, "model": r.model,
                       "config_hash": r.config_hash,
                       "weights_fingerprint": r.weights_fingerprint},
            "segmenter": (segmenter_record(segmenter, weights) if segmenter is not None else
                          {"config_hash": sha256_json(self.train_config),
                           "arch": self.train_config.arch}),
        })

    # --- the stages -------------------------------------------------------------------------

    def route(self, queries: Sequence[tuple[ImageLike, str]]) -> tuple[np.ndarray, float, float]:
        """Class probabilities ``[N, K]`` (router order) and the seconds the VLA and the router
        took for the whole batch."""

        start = time.perf_counter()
        states = query_states(self.loaded, [(_query_image(i), t) for i, t in queries],
                              self.router.layer, pool=self.router.pooling,
                              image_transform=self.router.image_transform,
                              batch_size=self.batch_size)
        mid = time.perf_counter()
        probs = np.asarray(self.router.predict_proba(states), dtype=np.float64)
        return probs, mid - start, time.perf_counter() - mid

    def predict(self, rgb: np.ndarray) -> Any:
        """The decoder's full-frame maps and normals of one image
        (:class:`segmentation.predict.Prediction`)."""

        fit = resolve_fit(self.fit, rgb.shape[:2], self.frame_hw)
        return predict_maps(self.decoder, rgb, self.train_config.crop, self.train_config.size,
                            self.loaded.device, fit=fit)

    def packets(self, prediction: Any, ranked: Sequence[str], depth: np.ndarray | None,
                intrinsics: tuple[float, float, float, float]) -> list[Any]:
        """The grasp packet of each class in ``ranked`` (Eq. 2)."""

        return [grasp_packet(prediction.probabilities, c, depth=depth, intrinsics=intrinsics,
                             normals=prediction.normals, tau=self.tau) for c in ranked]

    # --- answering ----------------------------------------------------------------------------

    def act(self, image: ImageLike, instruction: str, depth: Any = None, *,
            intrinsics: Any = None, top_k: int = 1) -> ActResult:
        """Answer one instruction about one image (see the module docstring)."""
        return next(self.act_many([Query(image, instruction, depth)], intrinsics=intrinsics,
                                  top_k=top_k))

    def act_many(self, queries: Sequence[Query], *, intrinsics: Any = None, top_k: int = 1,
                 skip: int = 0) -> Iterator[ActResult]:
        """Answer queries in order: the VLA in batches of ``batch_size`` (batch ``k`` is always
        queries ``k * batch_size ..``), the decoder once per distinct image of a batch. A
        query's ``vla`` and ``router`` timings are its share of its batch's.

        ``skip``: the first ``skip`` answers are not given (a resume that holds them); the batch
        they end in still runs whole through the VLA, so every answer given is the one an
        uninterrupted call gives, bit for bit.
        """
        if not 1 <= top_k <= len(self.router.classes):
            raise ValueError(f"--top-k: expected 1..{len(self.router.classes)} (the router's "
                             f"classes), got {top_k}")
        if intrinsics is not None:
            check_intrinsics(intrinsics_tuple(intrinsics))
        if skip >= len(queries):
            return
        for start in range(skip - skip % self.batch_size, len(queries), self.batch_size):
            batch = list(queries[start : start + self.batch_size])
            probs, vla_s, router_s = self.route([(q.image, q.instruction) for q in batch])
            decoded: dict[str, tuple[Any, float]] = {}
            for index, (query, row) in enumerate(zip(batch, probs, strict=True), start=start):
                if index >= skip:
                    yield self._answer(query, row, decoded, intrinsics, top_k,
                                       vla_s / len(batch), router_s / len(batch))

    @property
    def route_note(self) -> str | None:
        """Why this actor answers with the route alone, or None when its router's classes are
        the affordances the decoder has maps for."""
        if self.router.routes_affordances:
            return None
        return (f"route only: the router's classes ({', '.join(self.router.classes)}) are not "
                f"affordances the decoder has maps for ({', '.join(AFFORDANCES)})")

    def _answer(self, query: Query, row: np.ndarray, decoded: dict[str, tuple[Any, float]],
                intrinsics: Any, top_k: int, vla_s: float, router_s: float) -> ActResult:
        if self.route_note:
            return self._route_only(query, row, top_k, vla_s, router_s)
        rgb, image = _rgb(query.image)
        key = image if image is not None else f"id:{id(query.image)}"
        start = time.perf_counter()
        if key not in decoded:
            decoded[key] = (self.predict(rgb), time.perf_counter() - start)
            decoder_s = decoded[key][1]
        else:
            decoder_s = 0.0
        prediction = decoded[key][0]
        start = time.perf_counter()
        depth, depth_name = _depth(query.depth, rgb.shape[:2], image)
        if intrinsics is None:
            k, source, point_note = default_camera(*rgb.shape[:2])
        else:
            k, source, point_note = intrinsics_tuple(intrinsics), "given", None
        order = np.argsort(-row, kind="stable")[:top_k]
        ranked = [self.router.classes[i] for i in order]
        packets = self.packets(prediction, ranked, depth, k)
        if point_note is not None:
            packets = [replace(p, point=None) for p in packets]
        packet_s = time.perf_counter() - start
        timings = dict(zip(STAGES, (vla_s, router_s, decoder_s, packet_s), strict=True))
        timings["total"] = sum(timings.values())
        return ActResult(
            instruction=query.instruction, image=image, depth=depth_name,
            probabilities={c: float(p) for c, p in zip(self.router.classes, row, strict=True)},
            routed=ranked[0], routed_id=int(self.router.class_ids[order[0]]), ranked=ranked,
            packets=packets, layer=int(self.router.layer), intrinsics=k,
            intrinsics_source=source, fit=prediction.fit, window=prediction.window,
            timings=timings, prediction=prediction,
            point_note=point_note if depth is not None else None)

    def _route_only(self, query: Query, row: np.ndarray, top_k: int, vla_s: float,
                    router_s: float) -> ActResult:
        """The answer of a router whose classes the decoder has no maps for: the route."""
        order = np.argsort(-row, kind="stable")[:top_k]
        ranked = [self.router.classes[i] for i in order]
        image = str(query.image) if isinstance(query.image, (str, os.PathLike)) else None
        timings = {"vla": vla_s, "router": router_s, "decoder": 0.0, "packet": 0.0,
                   "total": vla_s + router_s}
        return ActResult(
            instruction=query.instruction, image=image, depth=None,
            probabilities={c: float(p) for c, p in zip(self.router.classes, row, strict=True)},
            routed=ranked[0], routed_id=int(self.router.class_ids[order[0]]), ranked=ranked,
            packets=[], layer=int(self.router.layer), intrinsics=(0.0, 0.0, 0.0, 0.0),
            intrinsics_source="none", fit="none", window=(0, 0, 0), timings=timings,
            route_note=self.route_note)

    def overlay(self, result: ActResult, image: ImageLike) -> np.ndarray:
        """RGB overlay of ``result`` on ``image`` (:func:`act.overlay.render_act_overlay`):
        the instruction, the routed class and its probability, each packet's mask at this
        actor's tau, contact point and normal arrow (or why there is none), and a legend."""
        return self.render_overlay(result, image).image

    def render_overlay(self, result: ActResult, image: ImageLike) -> ActOverlay:
        """:meth:`overlay` with a record of what it shows (the masks drawn, its text)."""
        return render_act_overlay(_rgb(image)[0], result, self.tau)


def _query_image(image: ImageLike) -> Any:
    """What ``query_states`` reads: a path as given, an array as a PIL image."""
    if isinstance(image, (str, os.PathLike)) or image is None or hasattr(image, "convert"):
        return image

    return Image.fromarray(np.asarray(image, dtype=np.uint8))

