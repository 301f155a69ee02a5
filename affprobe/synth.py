"""Synthetic UMD-style scenes: one labelled tool on a table, rendered by analytic ray casting.

Every frame comes with exact depth and exact surface normals (OpenCV camera frame, facing the
camera), which real UMD lacks. :func:`render_dataset` writes the UMD on-disk layout that
:class:`affprobe.umd.UMDDataset` reads; :func:`default_image_root` builds the default set once
in the cache.

Example:
    >>> sample = render_frame("knife", instance_seed=1, frame_seed=2, height=96, width=128)
    >>> sample["rgb"].shape, sample["depth"].dtype, np.unique(sample["label"]).tolist()
    ((96, 128, 3), dtype('float32'), [0, 1, 2])
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from affprobe.config import option
from affprobe.errors import WrongPathError
from affprobe.io import cache_dir, commit, fsync_path, make_temporary, write_run_info
from affprobe.kinds import SEGMENT_SYNTH
from affprobe.runfolder import remove_temporaries
from affprobe.synth_geometry import (
    Part,
    Pose,
    bounding_sphere,
    cast,
    rotation,
    rowdot,
)
from affprobe.synth_objects import Material, ObjectModel, build_object
from affprobe.taxonomy import CATEGORIES, check_category
from affprobe.umd import (
    KINECT_V1,
    SPLIT_IDS,
    UMD_HEIGHT,
    UMD_WIDTH,
    Intrinsics,
    write_frame_files,
    write_intrinsics,
    write_split_file,
)

DEFAULT_SET_NAME = "synthetic-v1"
_SHADOW_OFFSET = 1e-4  # metres along the normal, so a shadow ray does not hit its own surface


@dataclass(frozen=True)
class SynthConfig:
    """What :func:`render_dataset` renders (written to ``run.json`` beside the frames)."""

    instances_per_category: int = option(2, metavar="N", help="tool instances per category")
    frames_per_instance: int = option(3, metavar="M", help="frames rendered per instance")
    seed: int = option(0, help="seed of the instances and scenes")
    height: int = option(UMD_HEIGHT, help="frame height, pixels")
    width: int = option(UMD_WIDTH, help="frame width, pixels")
    categories: tuple[str, ...] = option(CATEGORIES, metavar="CAT[,CAT]",
                                         help="categories to render")


#: The set :func:`default_image_root` builds: 4 full-size images per category.
DEFAULT_SET = SynthConfig(instances_per_category=2, frames_per_instance=2, seed=0)


def frame_intrinsics(height: int, width: int) -> Intrinsics:
    """Kinect-v1 intrinsics scaled to a ``height`` x ``width`` frame."""
    return KINECT_V1.scaled(width / UMD_WIDTH, height / UMD_HEIGHT)


@dataclass(frozen=True)
class _Scene:
    parts: tuple[Part, ...]  # the object, in the camera frame
    materials: tuple[Material, ...]
    table_pose: Pose  # table frame (top face at z = 0) -> camera frame
    table_half: tuple[float, float]
    table_kind: int
    table_colours: np.ndarray  # [2, 3]
    table_freq: float
    light: np.ndarray  # unit vector towards the light, camera frame
    light_colour: np.ndarray
    ambient: float
    background: np.ndarray  # [2, 3] top and bottom colours


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation (rows: camera x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return rotation((0.0, 0.0, 1.0), roll) @ np.stack([right, down, forward])


def _scene(category: str, instance_seed: int, frame_seed: int, intr: Intrinsics,
           height: int) -> _Scene:
    index = CATEGORIES.index(check_category(category))
    model: ObjectModel = build_object(category, np.random.default_rng([index, instance_seed]))
    rng = np.random.default_rng([index, instance_seed, frame_seed, 1])

    yaw = rng.uniform(-np.pi, np.pi)
    place = Pose.at((*rng.uniform(-0.03, 0.03, 2), 0.0), rotation((0, 0, 1), yaw))
    world_parts = [p.moved(place) for p in model.parts]
    centre, radius = bounding_sphere(world_parts)

    low, high = model.azimuth_range or (-np.pi, np.pi)
    azimuth = yaw + rng.uniform(low, high)
    elevation = np.deg2rad(rng.uniform(38, 70))
    half_fov = np.arctan2(height / 2, intr.fy)
    distance = radius / np.sin(rng.uniform(0.5, 0.85) * half_fov)
    target = centre + rng.uniform(-0.15, 0.15, 3) * radius
    eye = target + distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
         np.sin(elevation)]
    )
    R = _look_at(eye, target, np.deg2rad(rng.uniform(-6, 6)))
    world_to_camera = Pose(R, -R @ eye)
    parts = tuple(p.moved(world_to_camera) for p in world_parts)

    table_in_world = Pose.at((*rng.uniform(-0.1, 0.1, 2), 0.0),
                             rotation((0, 0, 1), rng.uniform(-np.pi, np.pi)))
    kind = int(rng.integers(3))
    base = rng.uniform(0.25, 0.85, 3)
    second = np.clip(base * rng.uniform(0.55, 0.85) + rng.uniform(-0.05, 0.05, 3), 0, 1)

    light_el, light_az = np.deg2rad(rng.uniform(35, 80)), rng.uniform(-np.pi, np.pi)
    light_world = np.array([np.cos(light_el) * np.cos(light_az),
                            np.cos(light_el) * np.sin(light_az), np.sin(light_el)])
    wall = rng.uniform(0.1, 0.45, 3)
    return _Scene(
        parts=parts,
        materials=model.materials,
        table_pose=table_in_world.then(world_to_camera),
        table_half=(float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.3, 0.8))),
        table_kind=kind,
        table_colours=np.stack([base, second]),
        table_freq=float(rng.uniform(15, 45)),
        light=R @ light_world,
        light_colour=1.0 + rng.uniform(-0.08, 0.08, 3),
        ambient=float(rng.uniform(0.25, 0.42)),
        background=np.stack([wall, wall * rng.uniform(0.6, 0.9)]),
    )


def _cast_table(scene: _Scene, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera rays against the table top (a rectangle): ``t`` (inf: miss) and the hit points
    in the table's own x-y coordinates."""
    R, centre = scene.table_pose.R, scene.table_pose.t
    facing = rays @ R[:, 2]
    with np.errstate(divide="ignore"):
        t = np.where(facing < 0, (centre @ R[:, 2]) / facing, np.inf)
    finite = np.where(np.isfinite(t), t, 0.0)
    local = np.stack([finite * (rays @ R[:, k]) - centre @ R[:, k] for k in (0, 1)], -1)
    outside = (np.abs(local[:, 0]) > scene.table_half[0]) | (
        np.abs(local[:, 1]) > scene.table_half[1])
    t[outside] = np.inf
    return t, local


def _table_albedo(scene: _Scene, local: np.ndarray) -> np.ndarray:
    """Wood grain, plain, or checked cloth, at table coordinates ``local`` [N, 2]."""
    a, b = scene.table_colours
    f = scene.table_freq
    if scene.table_kind == 0:
        grain = 0.5 + 0.5 * np.sin(f * (local[:, 0] + 0.015 * np.sin(9 * local[:, 1])) * 6)
        mix = grain[:, None] ** 3
    elif scene.table_kind == 1:
        mix = np.zeros((len(local), 1))
    else:
        cells = np.floor(local[:, 0] * f / 3) + np.floor(local[:, 1] * f / 3)
        mix = (np.mod(cells, 2))[:, None]
    return a * (1 - mix) + b * mix


def render_frame(
    category: str, instance_seed: int, frame_seed: int, height: int = UMD_HEIGHT,
    width: int = UMD_WIDTH,
) -> dict:
    """Render one frame in memory.

    ``instance_seed`` fixes the object's shape and colours, ``frame_seed`` the pose, camera,
    light and table. Returns ``rgb`` uint8 [H, W, 3], ``depth`` float32 metres [H, W] (0 where
    the ray leaves the table), ``label`` uint8 [H, W] (object parts only), ``normals`` float32
    [H, W, 3] (unit, facing the camera; 0 where depth is 0) and ``intrinsics``.
    """
    if height < 8 or width < 8:
        raise ValueError(f"frame size {height}x{width} is too small; need at least 8x8")
    intr = frame_intrinsics(height, width)
    scene = _scene(category, instance_seed, frame_seed, intr, height)
    noise = np.random.default_rng([CATEGORIES.index(category), instance_seed, frame_seed, 2])

    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3)
    obj = cast(scene.parts, np.zeros((1, 3)), rays)
    table_t, table_xy = _cast_table(scene, rays)
    on_obj = obj.t <= table_t
    t = np.where(on_obj, obj.t, table_t)
    hit = np.isfinite(t)
    normal = np.where(on_obj[:, None], obj.normal, scene.table_pose.R[:, 2])
    normal[~hit] = 0.0

    outer_labels = [p.label for p in scene.parts] + [0]
    inner_labels = [p.label if p.inner_label is None else p.inner_label for p in scene.parts]
    part = np.where(on_obj & hit, obj.part, -1)  # -1 (table, nothing) picks the trailing 0
    label = np.where(obj.inner, np.array(inner_labels + [0], np.uint8)[part],
                     np.array(outer_labels, np.uint8)[part])

    # Shading, on the pixels that see a surface.
    rows = np.flatnonzero(hit)
    n, d = normal[rows], rays[rows]
    points = d * t[rows, None]
    facing = n @ scene.light
    lit = np.flatnonzero(facing > 0)
    shadow = cast(scene.parts, points[lit] + _SHADOW_OFFSET * n[lit],
                  np.broadcast_to(scene.light, (lit.size, 3)).copy(), normals=False)
    direct = np.zeros(rows.size)
    direct[lit] = np.where(np.isfinite(shadow.t), 0.0, facing[lit])

    albedo = np.empty((rows.size, 3))
    specular = np.full(rows.size, 0.05)
    shininess = np.full(rows.size, 8.0)
    hit_part = part[rows]
    table = hit_part < 0
    albedo[table] = _table_albedo(scene, table_xy[rows[table]])
    material = np.array([p.material for p in scene.parts])[np.maximum(hit_part, 0)]
    for m, mat in enumerate(scene.materials):
        sel = ~table & (material == m)
        albedo[sel], specular[sel], shininess[sel] = mat.albedo, mat.specular, mat.shininess
    albedo *= 1.0 + 0.03 * noise.standard_normal((rows.size, 1))

    halfway = scene.light - d / np.linalg.norm(d, axis=1, keepdims=True)
    halfway /= np.linalg.norm(halfway, axis=1, keepdims=True)
    highlight = specular * np.maximum(rowdot(n, halfway), 0) ** shininess * (direct > 0)
    shade = albedo * (scene.ambient + (1 - scene.ambient) * direct[:, None])
    fraction = (np.arange(height, dtype=np.float64) / height).repeat(width)[:, None]
    colour = scene.background[0] + (scene.background[1] - scene.background[0]) * fraction
    colour[rows] = (shade + highlight[:, None]) * scene.light_colour
    colour += 0.01 * noise.standard_normal(colour.shape, dtype=np.float32)
    rgb = np.clip(np.round(colour * 255), 0, 255).astype(np.uint8)

    return {
        "rgb": rgb.reshape(height, width, 3),
        "depth": np.where(hit, t, 0.0).astype(np.float32).reshape(height, width),
        "label": label.reshape(height, width),
        "normals": normal.astype(np.float32).reshape(height, width, 3),
        "intrinsics": intr,
    }


def instance_seed(seed: int, category: str, index: int) -> int:
    """The instance seed :func:`render_dataset` uses for instance ``index`` (1-based)."""
    state = np.random.SeedSequence([seed, CATEGORIES.index(category), index]).generate_state(1)
    return int(state[0])


def render_dataset(
    out: str | os.PathLike[str],
    instances_per_category: int = 2,
    frames_per_instance: int = 3,
    seed: int = 0,
    height: int = UMD_HEIGHT,
    width: int = UMD_WIDTH,
    progress: bool = True,
    categories: Sequence[str] | None = None,
) -> Path:
    """Render a synthetic set in the UMD layout into ``out`` (which must be absent or empty).

    Instances alternate train / test within each category (``_01`` train, ``_02`` test, ...),
    so both splits hold every category once there are two instances. The set is rendered in a
    temporary folder beside ``out`` (``.<out>.affprobe-<pid>-<random>.tmp``) and renamed at the
    end, so ``out`` is complete or absent; a rerun removes the temporary folders of killed runs
    into ``out`` (those whose process is gone), and nothing else.

    Example:
        >>> root = render_dataset(scratch / "synth", 2, 1, height=24, width=32, progress=False)
        >>> len(list((root / "tools").iterdir())), (root / "category_split.txt").is_file()
        (34, True)
    """
    from tqdm import tqdm

    out = Path(out)
    if instances_per_category < 1 or frames_per_instance < 1:
        raise ValueError(
            f"need at least one instance and one frame, got {instances_per_category} instances "
            f"per category and {frames_per_instance} frames per instance"
        )
    config = SynthConfig(instances_per_category, frames_per_instance, seed, height, width,
                         tuple(check_category(c) for c in (categories or CATEGORIES)))
    if out.is_symlink() and not out.exists():
        raise WrongPathError(f"output folder {out} is a broken symbolic link (to "
                             f"{os.readlink(out)}); remove it or pick a new folder")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output folder {out} is a file; pick a new folder")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"output folder {out} exists and is not empty; pick a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out.parent, of=out.name, dead_only=True)  # what killed runs left
    tmp = make_temporary(out, folder=True)
    try:
        _render_into(tmp, config, progress, tqdm)
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private
        fsync_path(tmp)
        commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _render_into(root: Path, config: SynthConfig, progress: bool, tqdm) -> None:
    split: dict[str, str] = {}
    jobs = []
    for category in config.categories:
        for k in range(1, config.instances_per_category + 1):
            name = f"{category}_{k:02d}"
            split[name] = SPLIT_IDS[1 if k % 2 else 2]
            jobs.extend((category, name, k, f) for f in range(1, config.frames_per_instance + 1))
    for category, name, k, f in tqdm(jobs, desc="render", unit="frame", disable=not progress):
        sample = render_frame(category, instance_seed(config.seed, category, k), f,
                              config.height, config.width)
        write_frame_files(root / "tools" / name, f"{name}_{f:08d}", sample["rgb"],
                          sample["depth"], sample["label"], sample["normals"])
    write_split_file(root, split)
    write_intrinsics(root, frame_intrinsics(config.height, config.width), config.height,
                     config.width)
    write_run_info(root, config, kind=SEGMENT_SYNTH)


def default_image_root(progress: bool = False) -> Path:
    """The default synthetic set in ``cache_dir() / "synthetic-v1"``, rendered on first use
    (saying so in one line on stderr; ``progress`` adds a bar over its frames).

    Safe when several processes ask at once: each renders into its own temporary folder and
    the first rename wins.
    """
    root = cache_dir() / DEFAULT_SET_NAME
    if (root / "run.json").is_file():
        return root
    print(f"rendering the synthetic image set in {root} (once: later runs reuse it)",
          file=sys.stderr, flush=True)
    c = DEFAULT_SET
    try:
        render_dataset(root, c.instances_per_category, c.frames_per_instance, c.seed, c.height,
                       c.width, progress=progress, categories=c.categories)
    except (FileExistsError, OSError):
        if not (root / "run.json").is_file():
            raise
    return root
