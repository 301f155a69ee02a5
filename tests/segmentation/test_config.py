"""Stage configs: every field has its flag, flags round-trip, --resume, validation, lazy API."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
from dataclasses import replace

import pytest

from affprobe.config import config_fields, config_from_arguments
from affprobe.io import to_jsonable
from affprobe.runfolder import mark_folder
from affprobe.synth import SynthConfig
from affprobe.umd import SUFFIXES, UMDDataset
from segmentation.cli import COMMAND_MODULES, main
from segmentation.cli_train import train_config
from segmentation.config import (
    AuditConfig,
    AugmentConfig,
    EvalConfig,
    NormalsConfig,
    PredictConfig,
    ReportConfig,
    TrainConfig,
)
from segmentation.plan import ProtocolConfig
from segmentation.run_config import config_from_dict

#: Each command, the config its flags come from, and the arguments it requires.
COMMANDS = {
    "train": (TrainConfig, ["--out", "run"]),
    "eval": (EvalConfig, []),
    "predict": (PredictConfig, ["mug.jpg", "--checkpoint", "run"]),
    "report": (ReportConfig, ["--run", "a=b", "--out", "r"]),
    "normals": (NormalsConfig, ["d.png", "--out", "o"]),
    "normals-audit": (AuditConfig, ["--data", "umd"]),
    "synth": (SynthConfig, ["--out", "s"]),
    "run": (ProtocolConfig, ["--data", "umd", "--out", "run"]),
}


@pytest.fixture(scope="module")
def commands() -> dict[str, argparse.ArgumentParser]:
    parser = argparse.ArgumentParser(prog="segment")
    sub = parser.add_subparsers(dest="command")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return sub.choices


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_config_field_has_a_flag_and_its_default(commands, command):
    config_class, required = COMMANDS[command]
    parser = commands[command]
    spec = parser.get_default("spec")
    assert sorted(leaf.path for leaf in spec.leaves) == sorted(config_fields(config_class))
    help_text = parser.format_help()
    for leaf in spec.leaves:
        assert leaf.flag in help_text, leaf.flag
    # With only the required arguments, the config is the dataclass's defaults.
    args = parser.parse_args(required)
    config = train_config(spec, args) if command == "train" else config_from_arguments(spec, args)
    expected = {"train": lambda: TrainConfig(out="run"),
                "run": lambda: ProtocolConfig(data="umd", out="run")}.get(command, config_class)()
    assert config == expected


def test_flags_round_trip_into_the_train_config(commands):
    parser = commands["train"]
    args = parser.parse_args(
        ["--out", "r", "--data", "umd", "--aug-rotate-deg", "5", "--taps", "1,4,7,10",
         "--no-augment", "--no-amp", "--no-normals", "--intrinsics", "1,2,3,4", "--max-frames",
         "8", "--arch", "deeplabv3", "--lr", "0.001"]
    )
    config = train_config(parser.get_default("spec"), args)
    assert config == TrainConfig(
        out="r", data="umd", augmentation=AugmentConfig(rotate_deg=5.0), taps=(1, 4, 7, 10),
        augment=False, amp=False, no_normals=True, intrinsics=(1.0, 2.0, 3.0, 4.0),
        max_frames=8, arch="deeplabv3", lr=1e-3,
    )
    predict = commands["predict"]
    args = predict.parse_args(["i", "--checkpoint", "c", "--task", "cut, grasp"])
    assert config_from_arguments(predict.get_default("spec"), args).tasks == ("cut", "grasp")


def test_resume_keeps_the_stored_settings_and_applies_the_flags_given(commands, tmp_path):
    stored = TrainConfig(data="umd", out=str(tmp_path), lr=5e-3, crop=84, size=84, epochs=3,
                         taps=(1, 4, 7, 10))
    mark_folder(tmp_path, "segment train", stored)
    parser, spec = commands["train"], commands["train"].get_default("spec")
    resumed = train_config(spec, parser.parse_args(["--out", str(tmp_path), "--resume",
                                                    "--epochs", "30"]))
    assert resumed == replace(stored, epochs=30, resume=True)
    # A flag given with its default value still overrides the stored one (the trainer then
    # refuses it: lr changes what is trained).
    changed = train_config(spec, parser.parse_args(["--out", str(tmp_path), "--resume",
                                                    "--lr", "1e-4"]))
    assert changed.lr == 1e-4 and changed.crop == 84


def test_config_round_trips_through_run_json(tmp_path):
    config = TrainConfig(data="umd", out=str(tmp_path), taps=(1, 4, 7, 10),
                         intrinsics=(1.0, 2.0, 3.0, 4.0), augmentation=AugmentConfig(flip_prob=0))
    assert config_from_dict(json.loads(json.dumps(to_jsonable(config)))) == config


def test_a_run_recorded_without_the_newer_settings_loads_as_it_was_trained(make_run,
                                                                          eval_scenes, tmp_path):
    """A run.json without ``tap_norm`` or ``split_seed``: raw taps, carve-out by its own seed."""
    from segmentation.checkpoint import load_run

    run = make_run(tmp_path / "old", eval_scenes, seed=7)
    record = json.loads((run / "run.json").read_text())
    assert record["config"]["tap_norm"] is True and record["config"]["split_seed"] == 0
    for key in ("tap_norm", "split_seed"):
        del record["config"][key]
    (run / "run.json").write_text(json.dumps(record))
    model, config = load_run(run)
    assert config.tap_norm is False and not model.backbone.norm
    assert config.split_seed == config.seed == 7


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (TrainConfig(size=100), "size 100 is not divisible by the backbone patch size 14"),
        (TrainConfig(val_fraction=1.0), r"val_fraction must be in \(0, 1\)"),
        (TrainConfig(median=4), "median filter size must be 0 \\(none\\) or odd, got 4"),
        (TrainConfig(decoder_channels=(8, 8)), "must have the same length"),
        (TrainConfig(taps=(2, 5, 12)), r"taps \[2, 5, 12\] must be distinct blocks in 0..11"),
        (TrainConfig(arch="unet"), "unknown arch 'unet'"),
        (TrainConfig(backbone="no such thing"), "neither a registry name"),
        (TrainConfig(arch="deeplabv3", deeplab_weights="/nonexistent.pth"),
         "weights file /nonexistent.pth does not exist"),
        (TrainConfig(deeplab_weights="w.pth"), "only used with --arch deeplabv3"),
        (TrainConfig(augmentation=AugmentConfig(scale_min=1.5)), "scale_min <= scale_max"),
        (TrainConfig(batch_size=0), "batch_size must be >= 1"),
        (TrainConfig(), r"data \(--data, a UMD-layout folder\) and out \(--out"),
        (TrainConfig(data="/nonexistent", out="r"), "data folder /nonexistent does not exist"),
        (TrainConfig(intrinsics=(1.0, 2.0, 3.0)), "four numbers fx,fy,cx,cy"),
        (EvalConfig(tau=1.0), r"tau.* in \(0, 1\), got 1.0"),
        (EvalConfig(tau=0.0), r"tau.* in \(0, 1\), got 0.0"),
        (EvalConfig(split="validation"), "unknown split 'validation'"),
        (EvalConfig(device="gpu"), "unknown device 'gpu'"),
        (PredictConfig(tasks=("slice",)), "unknown affordance 'slice'"),
        (ReportConfig(max_examples=0), "max_examples must be >= 1"),
        (NormalsConfig(max_jump=0), "max_jump must be > 0"),
        (AuditConfig(limit=-1), "limit must be >= 0"),
    ],
)
def test_validate_names_the_bad_setting(config, message):
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_validate_checks_the_frames_and_the_device(eval_scenes):
    with pytest.raises(ValueError, match=r"crop 448 is larger than the frames of .* \(64x80\)"):
        TrainConfig(data=str(eval_scenes), out="r").validate()
    TrainConfig(data=str(eval_scenes), out="r", crop=56, size=56, device="cpu").validate()
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="torch sees no CUDA device"):
            TrainConfig(data=str(eval_scenes), out="r", crop=56, size=56, device="cuda").validate()


def test_cli_train_reports_bad_input_in_one_line(eval_scenes, tmp_path, capsys):
    base = ["train", "--data", str(eval_scenes), "--out", str(tmp_path / "r"), "--crop", "56",
            "--num-workers", "0", "--no-progress"]
    assert main([*base, "--backbone", "tiny", "--size", "50"]) == 2
    assert "not divisible by the backbone patch size 14" in capsys.readouterr().err
    assert main([*base, "--backbone", str(tmp_path / "missing"), "--size", "56"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "missing") in err and err.count("\n") == 1
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing was written


def test_synth_takes_its_flags_from_synth_config(tmp_path):
    out = tmp_path / "synth"
    assert main(["synth", "--out", str(out), "--categories", "knife,mug", "--seed", "4",
                 "--instances-per-category", "1", "--frames-per-instance", "2", "--height", "48",
                 "--width", "64", "--no-progress"]) == 0
    assert UMDDataset(out).categories() == ["knife", "mug"]
    assert len(UMDDataset(out).frames()) == 4
    stored = json.loads((out / "run.json").read_text())["config"]
    assert stored == to_jsonable(SynthConfig(1, 2, 4, 48, 64, ("knife", "mug")))


def test_the_package_and_its_command_line_load_without_torch():
    code = (
        "import sys, importlib, segmentation, segmentation.cli as cli\n"
        "for name in cli.COMMAND_MODULES: importlib.import_module(name)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


def test_the_package_exports_its_verbs():
    import segmentation
    from segmentation import checkpoint, grasp, trainer

    assert segmentation.load_run is checkpoint.load_run
    assert segmentation.grasp_packet is grasp.grasp_packet
    assert segmentation.train is trainer.train  # the function, not the module
    assert set(segmentation.__all__) <= set(dir(segmentation))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        segmentation.nope  # noqa: B018


def test_the_help_says_what_the_commands_write_and_take(commands):
    synth = " ".join(commands["synth"].description.split())
    for suffix in SUFFIXES.values():  # the files a frame has, as the reader names them
        assert suffix in synth, suffix
    assert "_normals.npy" not in synth
    train = " ".join(commands["train"].format_help().split())
    assert "--epochs N epochs of the schedule (default: the run's value with --resume, else 25;" \
        in train
    assert "(default: --progress)" in train
    predict = " ".join(commands["predict"].format_help().split())
    assert "--isolation {none,gdino-name,gdino-generic}" in predict and "oracle" not in predict
    assert "--device auto|cpu|cuda[:N]" in predict and "(default: auto)" in predict
