"""Bad input is one line naming the file, never a traceback: decompression bombs, over-long
paths, malformed record values, pickled weights, and paths that are not what they should be."""

from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from affprobe.checkpoints import resolve_checkpoint
from affprobe.errors import (
    CorruptFileError,
    ImageTooLargeError,
    PickleRefusedError,
    WrongPathError,
    one_line,
)
from affprobe.images import MAX_PIXELS_ENV, image_size, read_depth_file, read_rgb
from affprobe.io import read_json
from affprobe.records import read_object, require
from affprobe.umd import UMDDataset
from affprobe.weights import load_pickled, weight_files
from probing.cli import main as probe
from segmentation.backbone import load_backbone, tiny_backbone_dir
from segmentation.cli import main as segment
from segmentation.config import ModelConfig
from segmentation.model import build_model

LONG = "x" * 300  # one path component over the usual 255-byte limit


def _bomb_png(path: Path, width: int, height: int) -> Path:
    """A real 1-bit PNG of ``width`` x ``height`` black pixels: a few kB that decode to far
    more (a decompression bomb)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    row = b"\0" * (1 + (width + 7) // 8)
    packer = zlib.compressobj(9)
    data = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    header = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data)
                     + chunk(b"IEND", b""))
    return path


def _one_line_exit_2(code: int, capsys: pytest.CaptureFixture, *needles: str) -> str:
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def test_a_decompression_bomb_is_refused_by_name_in_one_line(tmp_path, capsys, monkeypatch):
    bomb = _bomb_png(tmp_path / "bomb.png", 20_000, 20_000)  # 400 M pixels in about 50 kB
    assert bomb.stat().st_size < 100_000
    for read in (read_rgb, image_size, read_depth_file):
        with pytest.raises(ImageTooLargeError) as err:
            read(bomb)
        line = one_line(err.value)
        assert line.startswith(f"{bomb}: an image of 20000 x 20000 = 400,000,000 pixels")
        assert "limit of 178,956,970" in line and MAX_PIXELS_ENV in line and "\n" not in line
    code = segment(["normals", str(bomb), "--out", str(tmp_path / "normals")])
    _one_line_exit_2(code, capsys, str(bomb), "400,000,000 pixels", MAX_PIXELS_ENV)
    assert not (tmp_path / "normals").exists()  # refused before anything was written
    # Under the limit but over PIL's warning threshold (89 M): read without PIL's warning.
    big = _bomb_png(tmp_path / "big.png", 10_000, 10_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert image_size(big) == (10_000, 10_000)
    # The limit is the environment's: lowered, a small image is refused; a bad value is named.
    Image.new("RGB", (32, 24)).save(tmp_path / "small.png")
    monkeypatch.setenv(MAX_PIXELS_ENV, "768")
    assert read_rgb(tmp_path / "small.png").shape == (24, 32, 3)  # exactly at the limit
    monkeypatch.setenv(MAX_PIXELS_ENV, "767")
    with pytest.raises(ImageTooLargeError, match="768 pixels, over the limit of 767"):
        read_rgb(tmp_path / "small.png")
    monkeypatch.setenv(MAX_PIXELS_ENV, "-1")
    with pytest.raises(ValueError, match=f"{MAX_PIXELS_ENV}='-1': expected a whole number"):
        image_size(tmp_path / "small.png")


def test_an_over_long_path_is_one_line_naming_it(tmp_path, capsys):
    out = tmp_path / LONG / "set"
    code = segment(["synth", "--out", str(out), "--instances-per-category", "1",
                    "--frames-per-instance", "1", "--height", "24", "--width", "32",
                    "--categories", "knife", "--no-progress"])
    _one_line_exit_2(code, capsys, str(tmp_path / LONG), "File name too long",
                     "choose a shorter path")
    export = tmp_path / LONG / "prompts.csv"
    _one_line_exit_2(probe(["prompts", "--export", str(export)]), capsys, str(tmp_path / LONG),
                     "choose a shorter path")
    depth = tmp_path / "depth.png"
    Image.fromarray(np.full((24, 32), 800, np.uint16)).save(depth)
    code = segment(["normals", str(depth), "--out", str(tmp_path / LONG)])
    _one_line_exit_2(code, capsys, str(tmp_path / LONG), "choose a shorter path")


def test_a_malformed_record_value_is_one_line_naming_the_file_and_field(tmp_path, capsys):
    depth = tmp_path / "depth.png"
    Image.fromarray(np.full((24, 32), 800, np.uint16)).save(depth)
    out = tmp_path / "normals"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"kind": ["segment normals"]}))
    code = segment(["normals", str(depth), "--out", str(out)])
    _one_line_exit_2(code, capsys, f"{out / 'run.json'}: field kind is a list; expected a "
                     "string or null")
    assert sorted(p.name for p in out.iterdir()) == ["run.json"]  # nothing written
    (out / "run.json").write_text("[1, 2]")
    code = segment(["normals", str(depth), "--out", str(out)])
    _one_line_exit_2(code, capsys, f"{out / 'run.json'}: holds a list; expected a JSON object")


def test_require_checks_type_finiteness_range_and_presence(tmp_path):
    path = tmp_path / "record.json"
    path.write_text('{"layer": true, "scale": NaN, "seeds": [41, 4.5], "files": {"a": {}}}')
    record = read_object(path)
    cases = [
        (("layer", int), "field layer is true; expected an integer"),
        (("scale", float), "field scale is nan; expected a finite number"),
        (("seeds", list, {"each": int}), "field seeds[1] is a number (4.5); expected an integer"),
        ((("files", "a", "sha256"), str), 'field files.a.sha256 is missing; expected a string'),
        ((("files", "b"), dict), 'field files.b is missing; expected an object'),
        (("seeds", list, {"each": int, "interval": "[0, 10]"}),
         "field seeds[0] is an integer (41); expected an integer in [0, 10]"),
    ]
    for (key, expected, *options), message in cases:
        with pytest.raises(CorruptFileError) as err:
            require(record, key, expected, path, fix="fit it again",
                    **(options[0] if options else {}))
        assert str(err.value) == f"{path}: {message}; fit it again"
    assert require(record, "absent", int, path, optional=True) is None
    assert require({"x": 3}, "x", float, path, interval="(0, inf)") == 3


def test_intrinsics_of_a_data_set_are_checked_by_field(tmp_path):
    root = tmp_path / "umd"
    (root / "tools" / "knife_01").mkdir(parents=True)
    for data, field in (({"fx": -525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}, "fx"),
                        ({"fx": 525.0, "fy": "525", "cx": 319.5, "cy": 239.5}, "fy"),
                        ({"fx": 525.0, "fy": 525.0, "cx": 319.5}, "cy")):
        (root / "intrinsics.json").write_text(json.dumps(data))
        with pytest.raises(CorruptFileError, match=rf"intrinsics.json: field {field} is"):
            UMDDataset(root).intrinsics  # noqa: B018


def _pickled_backbone(tmp_path: Path, name: str, extra: dict | None = None) -> Path:
    """The tiny backbone's folder with its weights as ``pytorch_model.bin`` (a pickle)."""
    source = tiny_backbone_dir()
    folder = tmp_path / name
    folder.mkdir()
    shutil.copy(source / "config.json", folder)
    torch.save({**load_file(str(source / "model.safetensors")), **(extra or {})},
               folder / "pytorch_model.bin")
    return folder


def test_pickled_backbone_weights_load_only_with_allow_pickle(tmp_path):
    folder = _pickled_backbone(tmp_path, "pickled")
    with pytest.raises(PickleRefusedError) as err:
        load_backbone(str(folder))
    assert str(err.value).startswith(f"{folder} holds only pickled weights (pytorch_model.bin)")
    assert "--allow-pickle" in str(err.value)
    with pytest.raises(PickleRefusedError):  # the config's flag decides, for every command
        build_model(ModelConfig(backbone=str(folder)))
    x = torch.rand(1, 3, 56, 70)
    loaded = load_backbone(str(folder), allow_pickle=True)
    for got, want in zip(loaded(x), load_backbone("tiny")(x), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    # A pickle holding more than tensors is refused by name even with the flag, and no message
    # suggests weights_only=False.
    evil = _pickled_backbone(tmp_path, "evil", {"payload": Path("/etc")})
    with pytest.raises(CorruptFileError) as err:
        load_backbone(str(evil), allow_pickle=True)
    line = one_line(err.value)
    assert line.startswith(f"{evil / 'pytorch_model.bin'}: cannot load the DINOv2 backbone")
    assert "pathlib.PosixPath" in line and "weights_only" not in line and "\n" not in line
    # The same rule for a single file and for a folder.
    pt = tmp_path / "state.pt"
    torch.save({"w": torch.ones(2)}, pt)
    with pytest.raises(PickleRefusedError, match=rf"{pt}: pickled weights.*--allow-pickle"):
        load_pickled(pt, allow_pickle=False, fix="restore it")
    assert torch.equal(load_pickled(pt, allow_pickle=True, fix="restore it")["w"], torch.ones(2))
    assert weight_files(folder, allow_pickle=True) == [folder / "pytorch_model.bin"]
    with pytest.raises(PickleRefusedError, match="--allow-pickle"):
        ModelConfig(arch="deeplabv3", deeplab_weights=str(pt)).validate()


def test_paths_that_are_not_what_they_should_be_are_named(tmp_path, capsys):
    folder = tmp_path / "folder.json"
    folder.mkdir()
    with pytest.raises(WrongPathError, match=rf"{folder} is a folder; expected a JSON file"):
        read_json(folder)
    broken = tmp_path / "broken.png"
    broken.symlink_to(tmp_path / "gone.png")
    with pytest.raises(WrongPathError, match=rf"{broken} is a broken symbolic link \(to "):
        read_rgb(broken)
    with pytest.raises(WrongPathError, match=rf"{folder} is a folder; expected an image file"):
        read_rgb(folder)
    assert "not found" in str(pytest.raises(FileNotFoundError, read_rgb, tmp_path / "no.png")
                              .value)
    bad_npy = tmp_path / "depth.npy"
    bad_npy.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(CorruptFileError, match=rf"corrupt depth file {bad_npy} \("):
        read_depth_file(bad_npy)
    root = tmp_path / "umd"
    (root / "tools" / "knife_01").mkdir(parents=True)
    (root / "category_split.txt").write_bytes(b"1 knife_01\n\xff\xfe\n")
    with pytest.raises(CorruptFileError, match=r"category_split.txt: not UTF-8 text"):
        UMDDataset(root).split  # noqa: B018
    weights = tmp_path / "weights.bin"
    weights.write_bytes(b"x")
    with pytest.raises(FileExistsError, match=rf"{weights} is a file; expected a checkpoint"):
        resolve_checkpoint(weights)
    # An output folder that is a broken link: named as one, the link left as it is.
    depth = tmp_path / "depth.png"
    Image.fromarray(np.full((24, 32), 800, np.uint16)).save(depth)
    link = tmp_path / "out-link"
    link.symlink_to(tmp_path / "nowhere")
    _one_line_exit_2(segment(["normals", str(depth), "--out", str(link)]), capsys,
                     f"output folder {link} is a broken symbolic link")
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()
    _one_line_exit_2(segment(["normals", str(depth), "--out", str(link / "sub")]), capsys,
                     f"{link} is a broken symbolic link")


def test_high_bit_grey_and_alpha_become_the_right_8_bit_rgb(tmp_path):
    """16-bit greyscale is scaled from its full range (not clipped to white); transparent pixels
    are composited onto the stated gray, half-transparent ones blended with it."""
    from affprobe.images import BACKGROUND

    grey = np.array([[0, 257, 32896, 65535]], np.uint16)  # 0, 1, 128, 255 in 8 bits
    Image.fromarray(grey).save(tmp_path / "grey16.png")
    assert Image.open(tmp_path / "grey16.png").mode.startswith("I")
    rgb = read_rgb(tmp_path / "grey16.png")
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert rgb[0, :, 0].tolist() == [0, 1, 128, 255] and (rgb == rgb[..., :1]).all()

    rgba = np.array([[[255, 0, 0, 0], [255, 0, 0, 255], [0, 0, 255, 128]]], np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    rgb = read_rgb(tmp_path / "alpha.png").astype(int)
    assert rgb[0, 0].tolist() == list(BACKGROUND)  # transparent: the background, not red
    assert rgb[0, 1].tolist() == [255, 0, 0]  # opaque: unchanged
    blend = (128 * np.array([0, 0, 255]) + 127 * np.array(BACKGROUND)) / 255
    assert np.abs(rgb[0, 2] - blend).max() <= 1

