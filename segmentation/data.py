"""A torch Dataset over a UMD-layout folder: crop, targets, normals from depth (cached).

Splits: ``test`` is the official test categories (``category_split.txt``); ``train`` / ``val`` are a
seeded carve-out of the official training categories (``val_fraction`` of its frames, drawn with
``split_seed``, not the run's ``seed``: runs of different seeds share it); ``trainval`` is the
whole official training split.

Each item is a dict:

==============  ===========================================================================
``image``       float [3, H, W], RGB in [0, 1]
``label``       long [H, W], the single-label map (0 background, 1..7)
``target``      float [7, H, W], the multi-label target (see :mod:`segmentation.targets`)
``normals``     float [3, H, W], unit normals from depth (Sec. 4.3), 0 where undefined
``valid``       bool [H, W], valid depth
``depth``       float [H, W], metres, 0 where invalid
``intrinsics``  float [4], (fx, fy, cx, cy) of the returned (cropped / augmented) image
``frame``       dict of ``category``, ``instance``, ``frame`` (strings)
==============  ===========================================================================

H = W = ``size``: the centre ``crop`` x ``crop`` window of the frame (448 of 640 x 480 by default),
resized to ``size`` when the two differ; training items add the random joint augmentation.

Example:
    >>> ds = UMDSegmentationDataset(synth_root, "val", DataConfig(crop=56, size=56))
    >>> item = ds[0]
    >>> item["target"].shape, item["normals"].shape, item["frame"]["instance"]
    (torch.Size([7, 56, 56]), torch.Size([3, 56, 56]), 'cup_01')
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from affprobe.io import atomic_path, cache_dir, sha256_json, write_json
from affprobe.taxonomy import NUM_AFFORDANCES
from affprobe.umd import Frame, Intrinsics, UMDDataset
from segmentation.augment import augment, crop_matrix, warp
from segmentation.config import SPLITS, DataConfig
from segmentation.normals import normals_from_depth
from segmentation.targets import multilabel_target

_NORMALS_CACHE_VERSION = 1
#: The carve-out's defaults (``split_seed``, ``val_fraction``) come from here, as in training.
_DATA_DEFAULTS = DataConfig()


def split_frames(
    dataset: UMDDataset, split: str, seed: int = _DATA_DEFAULTS.split_seed,
    val_fraction: float = _DATA_DEFAULTS.val_fraction,
) -> list[Frame]:
    """The frames of ``split`` (see the module docstring), in dataset order; ``seed`` and
    ``val_fraction`` default to :class:`DataConfig`'s, so the carve-out is training's."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if not dataset.split:
        raise ValueError(
            f"{dataset.split_path} is missing or empty: the official category split decides "
            "train and test frames"
        )
    if split == "test":
        frames = dataset.frames(split="test")
    else:
        frames = dataset.frames(split="train")
        if split != "trainval":
            if not 0.0 < val_fraction < 1.0:
                raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
            order = np.random.default_rng(seed).permutation(len(frames))
            n_val = int(round(val_fraction * len(frames)))
            chosen = order[:n_val] if split == "val" else order[n_val:]
            frames = [frames[i] for i in np.sort(chosen)]
    if not frames:
        raise ValueError(f"split {split!r} of {dataset.root} has no frames")
    return frames


class UMDSegmentationDataset(Dataset):
    """Items for training and evaluating the decoder (see the module docstring).

    Args:
        root: a UMD-layout folder (real or synthetic).
        split: ``train``, ``val``, ``trainval`` or ``test``.
        config: crop, size, seed, carve-out, normal estimation and augmentation settings.
        augment: random joint augmentation; default on for ``train`` when ``config.augment``.
        frames: use these frames instead of the split's.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        config: DataConfig | None = None,
        *,
        augment: bool | None = None,
        frames: list[Frame] | None = None,
    ) -> None:
        self.config = config if config is not None else DataConfig()
        DataConfig.validate(self.config)
        intrinsics = Intrinsics(*self.config.intrinsics) if self.config.intrinsics else None
        self.umd = UMDDataset(root, intrinsics)
        self.split = split
        if frames is None:
            frames = split_frames(self.umd, split, self.config.split_seed,
                                  self.config.val_fraction)
            if self.config.max_frames is not None and len(frames) > self.config.max_frames:
                picks = np.linspace(0, len(frames) - 1, self.config.max_frames).round()
                frames = [frames[int(i)] for i in picks]
        self.frames = list(frames)
        self.augment = (split == "train" and self.config.augment) if augment is None else augment
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draw: item i of epoch e is seeded by (seed, e, i)."""
        self.epoch = epoch

    @property
    def cache_root(self) -> Path | None:
        setting = self.config.normals_cache
        if setting == "none":
            return None
        return cache_dir() / "normals" if setting == "auto" else Path(setting)

    def read_frame(self, frame: Frame) -> dict[str, torch.Tensor]:
        """The full-size frame as tensors (no crop), checking that the files agree in size."""
        rgb = self.umd.read_rgb(frame)
        depth = self.umd.read_depth(frame)
        label = self.umd.read_label(frame)
        shapes = {"rgb": rgb.shape[:2], "depth": depth.shape, "label": label.shape}
        if len(set(shapes.values())) != 1:
            raise ValueError(
                f"frame {frame.instance}_{frame.frame}: sizes differ: "
                + ", ".join(
                    f"{kind} {path} is {shapes[kind][0]}x{shapes[kind][1]}"
                    for kind, path in (
                        ("rgb", frame.rgb_path),
                        ("depth", frame.depth_path),
                        ("label", frame.label_path),
                    )
                )
            )
        normals = self.normals(frame, depth)
        k = self.umd.intrinsics
        return {
            "image": torch.tensor(rgb).permute(2, 0, 1).float() / 255.0,
            "label": torch.from_numpy(label.astype(np.int64)),
            "depth": torch.from_numpy(depth),
            "valid": torch.from_numpy(depth > 0),
            "normals": torch.from_numpy(normals).permute(2, 0, 1).contiguous(),
            "intrinsics": torch.tensor([k.fx, k.fy, k.cx, k.cy], dtype=torch.float32),
        }

    def normals(self, frame: Frame, depth: np.ndarray) -> np.ndarray:
        """Normals [H, W, 3] of a frame: from depth (stored as float16 in the on-disk cache, about
        0.03 degrees of rounding) or the synthetic file."""
        if self.config.normals_source == "file":
            normals = self.umd.read_normals(frame)
            if normals.shape[:2] != depth.shape:
                raise ValueError(
                    f"normals {frame.normals_path} are {normals.shape[:2]}, depth "
                    f"{frame.depth_path} is {depth.shape}; they must match"
                )
            return normals
        k = self.umd.intrinsics
        settings = (self.config.median, self.config.max_jump)
        root = self.cache_root
        if root is None:
            return _stored(normals_from_depth(depth, k, *settings)[0].astype(np.float16))
        stat = frame.depth_path.stat()
        key = sha256_json(
            [
                _NORMALS_CACHE_VERSION,
                str(frame.depth_path.resolve()),
                stat.st_size,
                stat.st_mtime_ns,
                [k.fx, k.fy, k.cx, k.cy],
                *settings,
            ]
        )
        path = root / key[:2] / f"{key}.npy"
        if path.is_file():
            try:
                cached = np.load(path)
            except (ValueError, OSError):
                cached = None  # a damaged cache entry is recomputed
            if cached is not None and cached.shape == (*depth.shape, 3):
                return _stored(cached)
        half = normals_from_depth(depth, k, *settings)[0].astype(np.float16)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, half)
        return _stored(half)

    def __getitem__(self, index: int) -> dict[str, object]:
        frame = self.frames[index]
        sample = self.read_frame(frame)
        height, width = sample["label"].shape
        crop, size = self.config.crop, self.config.size
        if crop > height or crop > width:
            raise ValueError(
                f"crop {crop} is larger than frame {frame.rgb_path} ({height}x{width})"
            )
        if self.augment:
            rng = np.random.default_rng([self.config.seed, self.epoch, index])
            base = crop_matrix((height, width), crop, size)
            sample = augment(sample, rng, self.config.augmentation, base, size)
        elif crop == size:
            sample = _center_crop(sample, crop)
        else:
            sample = warp(sample, crop_matrix((height, width), crop, size), (size, size))
        where = str(frame.label_path)
        return {
            "image": sample["image"],
            "label": sample["label"],
            "target": multilabel_target(sample["label"], where),
            "normals": sample["normals"],
            "valid": sample["valid"],
            "depth": sample["depth"],
            "intrinsics": sample["intrinsics"],
            "frame": {"category": frame.category, "instance": frame.instance, "frame": frame.frame},
        }

    def pixel_counts(self, progress: bool = False) -> tuple[list[int], int]:
        """Per-class positive pixel counts N_c^+ and the pixel total over this split's centre
        crops, computed once and cached (keyed by the label files and the crop)."""
        from tqdm.auto import tqdm

        key = sha256_json(
            [
                self.config.crop,
                [
                    (str(f.label_path.resolve()), f.label_path.stat().st_mtime_ns)
                    for f in self.frames
                ],
            ]
        )
        path = cache_dir() / "pixel-counts" / f"{key}.json"
        if path.is_file():
            data = json.loads(path.read_text(encoding="utf-8"))
            return [int(c) for c in data["positive"]], int(data["total"])
        positive = np.zeros(NUM_AFFORDANCES + 1, dtype=np.int64)
        crop = self.config.crop
        for frame in tqdm(self.frames, desc="pixel counts", disable=not progress):
            label = self.umd.read_label(frame)
            height, width = label.shape
            if crop > height or crop > width:
                raise ValueError(
                    f"crop {crop} is larger than label map {frame.label_path} ({height}x{width})"
                )
            y0, x0 = (height - crop) // 2, (width - crop) // 2
            window = label[y0 : y0 + crop, x0 : x0 + crop]
            positive += np.bincount(window.ravel(), minlength=NUM_AFFORDANCES + 1)
        total = len(self.frames) * crop * crop
        counts = [int(c) for c in positive[1:]]
        write_json(path, {"positive": counts, "total": total, "frames": len(self.frames)})
        return counts, total


def _stored(half: np.ndarray) -> np.ndarray:
    """float16 normals (as cached) -> unit float32; every path goes through it, so items are
    identical whether the cache was hit or not."""
    normals = half.astype(np.float32)
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    return np.where(norm > 0.5, normals / np.maximum(norm, 1e-6), 0.0).astype(np.float32)


def _center_crop(sample: dict[str, torch.Tensor], crop: int) -> dict[str, torch.Tensor]:
    height, width = sample["label"].shape
    y0, x0 = (height - crop) // 2, (width - crop) // 2
    out = {
        key: value[..., y0 : y0 + crop, x0 : x0 + crop]
        for key, value in sample.items()
        if key != "intrinsics"
    }
    fx, fy, cx, cy = sample["intrinsics"].tolist()
    out["intrinsics"] = torch.tensor([fx, fy, cx - x0, cy - y0], dtype=torch.float32)
    return {key: value.contiguous() for key, value in out.items()}
