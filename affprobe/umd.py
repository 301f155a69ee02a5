"""Read (and write) the UMD Part-Affordance on-disk layout, real or synthetic.

Layout (Myers et al., ICRA 2015), under ``root`` or ``root/part-affordance-dataset``::

    category_split.txt                      lines "<id> <name>": 1 train, 2 test
    tools/<tool>_<NN>/<tool>_<NN>_<frame>_rgb.jpg     480x640 RGB
    tools/<tool>_<NN>/<tool>_<NN>_<frame>_depth.png   uint16, millimetres, 0 = no reading
    tools/<tool>_<NN>/<tool>_<NN>_<frame>_label.mat   ``gt_label`` uint8, 0 bg, 1..7 affordance
    tools/<tool>_<NN>/<tool>_<NN>_<frame>_normals.npz synthetic only: float32 [H, W, 3]
    intrinsics.json                          synthetic only: the rendering camera

A name in the split file may be an instance folder (``knife_01``) or a whole category (``knife``).

Example:
    >>> ds = UMDDataset(umd_root)
    >>> frame = ds.frames(split="test", categories=["mug"])[0]
    >>> ds.read_depth(frame).dtype, ds.intrinsics.matrix().shape
    (dtype('float32'), (3, 3))
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import re
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from affprobe.errors import CorruptFileError
from affprobe.images import read_depth, read_rgb
from affprobe.io import atomic_path, existing_file, sha256_file, write_json
from affprobe.records import read_object, require
from affprobe.taxonomy import (
    AFFORDANCE_IDS,
    CATEGORIES,
    CATEGORY_AFFORDANCES,
    ID_TO_AFFORDANCE,
    NUM_AFFORDANCES,
    check_category,
)

SPLIT_FILE = "category_split.txt"
INTRINSICS_FILE = "intrinsics.json"
NORMALS_KEY = "normals"
SPLIT_IDS = {1: "train", 2: "test"}
SUFFIXES = {
    "rgb": "_rgb.jpg",
    "depth": "_depth.png",
    "label": "_label.mat",
    "normals": "_normals.npz",
}
JPEG_QUALITY = 90
_INSTANCE_RE = re.compile(r"^([a-z]+)_(\d+)$")
# MAT-file header text; scipy's default embeds the current time, which would break byte-equality.
_MAT_HEADER = b"MATLAB 5.0 MAT-file, written by affprobe"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics; pixel (u, v) = (column, row) of a pixel centre.

    A 3-D point is ``P = Z * K^-1 (u, v, 1)``.

    Example:
        >>> KINECT_V1.scaled(0.2, 0.2).fx
        105.0
    """

    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, sx: float, sy: float) -> Intrinsics:
        """Intrinsics after resizing the image by ``sx`` (width) and ``sy`` (height).

        Pixel centres map as ``u' = (u + 0.5) * sx - 0.5`` (PIL / torch ``align_corners=False``).
        """
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5
        )

    def cropped(self, x0: float, y0: float) -> Intrinsics:
        """Intrinsics after cropping with the new top-left corner at column ``x0``, row ``y0``."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0)


KINECT_V1 = Intrinsics(525.0, 525.0, 320.0, 240.0)
UMD_HEIGHT, UMD_WIDTH = 480, 640


@dataclass(frozen=True)
class Frame:
    """One UMD frame: where its files are and which split its instance belongs to."""

    category: str
    instance: str
    frame: str
    rgb_path: Path
    depth_path: Path
    label_path: Path
    normals_path: Path | None
    split: str | None


class UMDDataset:
    """A UMD Part-Affordance folder (real or rendered by :mod:`affprobe.synth`).

    Args:
        root: the folder holding ``tools/`` (or holding ``part-affordance-dataset/tools/``).
        intrinsics: camera intrinsics; ``None`` reads ``intrinsics.json`` when the folder has
            one (synthetic sets) and otherwise uses :data:`KINECT_V1`.
        split_file: the split to read (``category_split.txt``; real UMD also ships
            ``novel_split.txt``). A missing split file leaves every ``Frame.split`` as ``None``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        intrinsics: Intrinsics | None = None,
        split_file: str = SPLIT_FILE,
    ) -> None:
        self.root = _find_root(Path(root))
        self.tools_dir = self.root / "tools"
        self.intrinsics = intrinsics if intrinsics is not None else _read_intrinsics(self.root)
        self.split_path = self.root / split_file
        self._instance_dirs = _list_instances(self.tools_dir)

    def instances(self) -> list[str]:
        """Sorted instance folder names, e.g. ``["bowl_01", ..., "turner_02"]``."""
        return list(self._instance_dirs)

    def categories(self) -> list[str]:
        """Sorted categories that have at least one instance."""
        return sorted({_category_of(name) for name in self._instance_dirs})

    @cached_property
    def split(self) -> dict[str, str]:
        """Instance name -> ``"train"`` / ``"test"`` for every instance the split file lists."""
        if not self.split_path.is_file():
            return {}
        return _parse_split(self.split_path, self._instance_dirs)

    def frames(
        self, split: str | None = None, categories: Iterable[str] | None = None
    ) -> list[Frame]:
        """Frames sorted by instance then frame id, optionally of one split or some categories."""
        if split not in (None, *SPLIT_IDS.values()):
            raise ValueError(f"unknown split {split!r}; expected 'train', 'test' or None")
        wanted = None if categories is None else {check_category(c) for c in categories}
        out = []
        for instance, frames in self._frames_by_instance.items():
            if wanted is not None and _category_of(instance) not in wanted:
                continue
            if split is not None and self.split.get(instance) != split:
                continue
            out.extend(frames)
        return out

    @cached_property
    def _frames_by_instance(self) -> dict[str, list[Frame]]:
        return {name: self._instance_frames(name, self.split.get(name))
                for name in self._instance_dirs}

    def _instance_frames(self, instance: str, split: str | None) -> list[Frame]:
        folder = self.tools_dir / instance
        names = set(os.listdir(folder))
        prefix, rgb_suffix = f"{instance}_", SUFFIXES["rgb"]
        ids = [
            n[len(prefix) : -len(rgb_suffix)]
            for n in names
            if n.startswith(prefix) and n.endswith(rgb_suffix)
        ]
        frames = []
        for frame_id in sorted(ids, key=_natural_key):
            stem = f"{instance}_{frame_id}"
            normals = stem + SUFFIXES["normals"]
            frames.append(
                Frame(
                    category=_category_of(instance),
                    instance=instance,
                    frame=frame_id,
                    rgb_path=folder / (stem + SUFFIXES["rgb"]),
                    depth_path=folder / (stem + SUFFIXES["depth"]),
                    label_path=folder / (stem + SUFFIXES["label"]),
                    normals_path=folder / normals if normals in names else None,
                    split=split,
                )
            )
        return frames

    # Readers: every one names the file it failed on.

    def read_rgb(self, frame: Frame) -> np.ndarray:
        """RGB image, uint8 [H, W, 3], as stored (no EXIF turn)."""
        return read_rgb(frame.rgb_path, exif=False)

    def read_depth(self, frame: Frame) -> np.ndarray:
        """Depth in metres, float32 [H, W]; 0 where the sensor gave no reading."""
        return read_depth(frame.depth_path)

    def read_label(self, frame: Frame) -> np.ndarray:
        """Affordance label map, uint8 [H, W] with ids 0 (background) .. 7."""
        return read_label(frame.label_path)

    def read_normals(self, frame: Frame) -> np.ndarray:
        """Exact surface normals (synthetic sets only), float32 [H, W, 3]; 0 where no depth."""
        if frame.normals_path is None:
            expected = frame.label_path.with_name(
                f"{frame.instance}_{frame.frame}{SUFFIXES['normals']}")
            raise FileNotFoundError(
                f"no normals file {expected}: only synthetic UMD sets (affprobe.synth) have them; "
                "compute normals from depth for real UMD"
            )
        return read_normals(frame.normals_path)


def _find_root(root: Path) -> Path:
    for candidate in (root, root / "part-affordance-dataset"):
        if (candidate / "tools").is_dir():
            return candidate
    raise FileNotFoundError(
        f"{root} is not a UMD Part-Affordance folder: expected {root}/tools/<tool>_<NN>/"
        f"<tool>_<NN>_<frame>_rgb.jpg (or the same under {root}/part-affordance-dataset)"
    )


def _category_of(instance: str) -> str:
    return instance.rsplit("_", 1)[0]


def _natural_key(text: str) -> tuple[int, int | str]:
    return (0, int(text)) if text.isdigit() else (1, text)


def _list_instances(tools_dir: Path) -> list[str]:
    names = []
    for entry in sorted(os.listdir(tools_dir)):
        if entry.startswith(".") or not (tools_dir / entry).is_dir():
            continue
        match = _INSTANCE_RE.match(entry)
        if match is None or match.group(1) not in CATEGORY_AFFORDANCES:
            raise ValueError(
                f"unexpected folder {tools_dir / entry}: UMD instance folders are named "
                f"<category>_<NN> with a category among {', '.join(CATEGORIES)}"
            )
        names.append(entry)
    if not names:
        raise FileNotFoundError(f"{tools_dir} holds no <category>_<NN> instance folders")
    return names


def _parse_split(path: Path, instances: Sequence[str]) -> dict[str, str]:
    by_category: dict[str, list[str]] = {}
    for name in instances:
        by_category.setdefault(_category_of(name), []).append(name)
    split: dict[str, str] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise CorruptFileError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); "
                               "expected lines '<id> <name>'") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 2 or not fields[0].isdigit() or int(fields[0]) not in SPLIT_IDS:
            raise ValueError(
                f"{path}:{lineno}: expected '<id> <name>' with id 1 (train) or 2 (test), "
                f"got {line!r}"
            )
        value, name = SPLIT_IDS[int(fields[0])], fields[1]
        if name in instances:
            targets = [name]
        elif name in CATEGORY_AFFORDANCES:
            targets = by_category.get(name, [])
        else:
            # Real UMD lists every instance; a subset copy may lack some folders.
            if _INSTANCE_RE.match(name) and _category_of(name) in CATEGORY_AFFORDANCES:
                continue
            raise ValueError(f"{path}:{lineno}: {name!r} is neither an instance nor a category")
        for target in targets:
            if split.setdefault(target, value) != value:
                raise ValueError(f"{path}:{lineno}: {target} is listed as both train and test")
    return split


def _read_intrinsics(root: Path) -> Intrinsics:
    path = root / INTRINSICS_FILE
    if not path.exists():
        return KINECT_V1
    fix = "restore it, or delete it to use the Kinect v1 camera"
    try:
        data = read_object(path, fix=fix)
    except CorruptFileError as err:
        raise CorruptFileError(f"corrupt intrinsics file {err}") from None
    focal = [require(data, k, float, path, fix=fix, interval="(0, inf)") for k in ("fx", "fy")]
    centre = [require(data, k, float, path, fix=fix) for k in ("cx", "cy")]
    return Intrinsics(*(float(v) for v in (*focal, *centre)))


def read_label(path: str | os.PathLike[str]) -> np.ndarray:
    """Read ``gt_label`` from a UMD ``_label.mat`` as uint8 [H, W], checking ids are 0..7."""
    from scipy.io import loadmat

    path = existing_file(path, f"missing file {Path(path)}", "a UMD _label.mat file")
    try:
        mat = loadmat(path)
    except Exception as err:  # scipy raises several unrelated types on bad bytes
        raise ValueError(f"corrupt label file {path}: {err}") from None
    if "gt_label" not in mat:
        found = sorted(k for k in mat if not k.startswith("__"))
        raise ValueError(f"label file {path} has no 'gt_label' variable (found {found})")
    label = np.asarray(mat["gt_label"])
    whole = np.issubdtype(label.dtype, np.integer) or (
        np.issubdtype(label.dtype, np.floating) and bool(np.all(label == np.round(label)))
    )  # MATLAB may store the ids as doubles
    if label.ndim != 2 or not whole:
        raise ValueError(
            f"label file {path}: gt_label is {label.dtype} {label.shape}; expected integer "
            "ids [H, W]"
        )
    bad = np.setdiff1d(np.unique(label), np.arange(NUM_AFFORDANCES + 1))
    if bad.size:
        raise ValueError(
            f"label file {path} holds ids {bad.tolist()}; expected 0 (background) to "
            f"{NUM_AFFORDANCES} ({', '.join(f'{i} {a}' for a, i in AFFORDANCE_IDS.items())})"
        )
    return label.astype(np.uint8)


def read_normals(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a synthetic ``_normals.npz`` (array ``normals``) as float32 [H, W, 3]."""
    path = existing_file(path, f"missing file {Path(path)}",
                         f"an .npz holding {NORMALS_KEY!r}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            normals = archive[NORMALS_KEY]
    except (ValueError, OSError, KeyError, zipfile.BadZipFile) as err:
        raise ValueError(
            f"corrupt normals file {path} (expected an .npz holding {NORMALS_KEY!r}): {err}"
        ) from None
    if normals.ndim != 3 or normals.shape[2] != 3 or normals.dtype != np.float32:
        raise ValueError(
            f"normals file {path} is {normals.dtype} {normals.shape}; expected float32 [H, W, 3]"
        )
    return normals


# Writers of the same layout (used by the synthetic renderer).


def write_frame_files(
    folder: str | os.PathLike[str],
    stem: str,
    rgb: np.ndarray,
    depth: np.ndarray,
    label: np.ndarray,
    normals: np.ndarray | None = None,
) -> None:
    """Write one frame in the UMD layout (byte-deterministic), each file atomically.

    ``depth`` is float32 metres and is stored rounded to whole millimetres.
    """
    from PIL import Image
    from scipy.io import savemat

    folder = Path(folder)
    if depth.max(initial=0) * 1000.0 >= 65535.5:
        raise ValueError(f"{stem}: depth beyond 65.535 m does not fit a uint16 millimetre PNG")
    with atomic_path(folder / (stem + SUFFIXES["rgb"])) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB").save(
            tmp, format="JPEG", quality=JPEG_QUALITY
        )
    mm = np.round(np.asarray(depth, dtype=np.float64) * 1000.0).astype(np.uint16)
    with atomic_path(folder / (stem + SUFFIXES["depth"])) as tmp:
        Image.fromarray(mm).save(tmp, format="PNG", compress_level=6)
    buffer = io.BytesIO()
    savemat(buffer, {"gt_label": np.asarray(label, dtype=np.uint8)}, do_compression=True)
    data = bytearray(buffer.getvalue())
    data[:116] = _MAT_HEADER.ljust(116, b" ")
    with atomic_path(folder / (stem + SUFFIXES["label"])) as tmp:
        tmp.write_bytes(bytes(data))
    if normals is not None:
        array = io.BytesIO()
        np.lib.format.write_array(array, np.asarray(normals, dtype=np.float32), allow_pickle=False)
        # A fixed zip timestamp keeps the archive byte-identical across runs (np.savez stamps now).
        entry = zipfile.ZipInfo(f"{NORMALS_KEY}.npy", date_time=(1980, 1, 1, 0, 0, 0))
        entry.compress_type = zipfile.ZIP_DEFLATED
        with atomic_path(folder / (stem + SUFFIXES["normals"])) as tmp:
            with zipfile.ZipFile(tmp, "w") as archive:
                archive.writestr(entry, array.getvalue(), compresslevel=6)


def write_split_file(root: str | os.PathLike[str], split: dict[str, str]) -> Path:
    """Write ``category_split.txt`` (``<id> <instance>`` per line, sorted by instance)."""
    ids = {name: i for i, name in SPLIT_IDS.items()}
    lines = [f"{ids[value]} {instance}\n" for instance, value in sorted(split.items())]
    path = Path(root) / SPLIT_FILE
    with atomic_path(path) as tmp:
        tmp.write_text("".join(lines), encoding="utf-8")
    return path


def write_intrinsics(root: str | os.PathLike[str], intrinsics: Intrinsics, height: int,
                     width: int) -> Path:
    """Write ``intrinsics.json`` so :class:`UMDDataset` picks up the rendering camera."""
    return write_json(
        Path(root) / INTRINSICS_FILE, {**dataclasses.asdict(intrinsics), "height": height,
                                       "width": width}
    )


# Image choice for the probing half.


def pick_images(
    root: str | os.PathLike[str], per_category: int = 4, seed: int = 0
) -> dict[str, list[Path]]:
    """Choose ``per_category`` RGB images of every category, spread over its instances.

    Instances are visited round-robin in a seeded order, each contributing a seeded choice of
    its frames, so 4 images of a category with 2 instances take 2 from each.

    Example:
        >>> images = pick_images(umd_root, per_category=4)
        >>> len(images), sum(len(v) for v in images.values())
        (17, 68)
    """
    if per_category < 1:
        raise ValueError(f"per_category must be >= 1, got {per_category}")
    dataset = UMDDataset(root)
    by_instance: dict[str, list[Path]] = {}
    for frame in dataset.frames():
        by_instance.setdefault(frame.instance, []).append(frame.rgb_path)
    chosen: dict[str, list[Path]] = {}
    for index, category in enumerate(CATEGORIES):
        rng = np.random.default_rng([seed, index])
        instances = [name for name in dataset.instances() if _category_of(name) == category]
        total = sum(len(by_instance.get(name, [])) for name in instances)
        if total < per_category:
            raise ValueError(
                f"category {category!r} has {total} images in {dataset.root}, "
                f"need {per_category} per category"
            )
        queues = []
        for position in rng.permutation(len(instances)):
            paths = by_instance.get(instances[position], [])
            queues.append([paths[i] for i in rng.permutation(len(paths))])
        picks: list[Path] = []
        depth = 0
        while len(picks) < per_category:
            picks.extend(q[depth] for q in queues if depth < len(q))
            depth += 1
        chosen[category] = picks[:per_category]
    return chosen


def image_set_hash(paths: Iterable[str | os.PathLike[str]]) -> str:
    """SHA-256 over the files' bytes, in the given order (reordering changes the hash)."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(bytes.fromhex(sha256_file(path)))
    return digest.hexdigest()


def check_taxonomy(
    root: str | os.PathLike[str], max_frames_per_instance: int | None = 10
) -> list[str]:
    """Compare :data:`CATEGORY_AFFORDANCES` with the label ids found in ``root``'s label maps.

    Reads up to ``max_frames_per_instance`` evenly spaced frames of every instance (``None``:
    all). Returns one line per disagreement; an empty list means the table and data agree.
    """
    if max_frames_per_instance is not None and max_frames_per_instance < 1:
        raise ValueError(f"max_frames_per_instance must be >= 1, got {max_frames_per_instance}")
    dataset = UMDDataset(root)
    found: dict[str, set[int]] = {}
    by_instance: dict[str, list[Frame]] = {}
    for frame in dataset.frames():
        by_instance.setdefault(frame.instance, []).append(frame)
    for frames in by_instance.values():
        if max_frames_per_instance is not None and len(frames) > max_frames_per_instance:
            picks = np.linspace(0, len(frames) - 1, max_frames_per_instance).round().astype(int)
            frames = [frames[i] for i in picks]
        for frame in frames:
            ids = np.unique(dataset.read_label(frame))
            found.setdefault(frame.category, set()).update(int(i) for i in ids if i != 0)
    differences = []
    for category in CATEGORIES:
        expected = {AFFORDANCE_IDS[a] for a in CATEGORY_AFFORDANCES[category]}
        if category not in found:
            differences.append(f"{category}: no frames in {dataset.root}")
            continue
        for kind, ids in (("missing", expected - found[category]),
                          ("unexpected", found[category] - expected)):
            if ids:
                names = ", ".join(f"{i} ({ID_TO_AFFORDANCE[i]})" for i in sorted(ids))
                differences.append(f"{category}: {kind} label ids {names}")
    return differences
