"""The stage configs and the commands built from them: every field has a flag, every setting is
validated before any model loads, and the notebook API is one light import."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys

import pytest

from affprobe.config import add_config_arguments, config_fields, config_from_arguments
from probing.cli import COMMAND_MODULES, main
from probing.config import (
    ExtractConfig,
    LinearSettings,
    MLPSettings,
    ReportConfig,
    RouterConfig,
    RunConfig,
    SweepConfig,
)

COMMANDS = {"extract": ExtractConfig, "sweep": SweepConfig, "report": ReportConfig,
            "run": RunConfig}


def command_flags(command: str) -> set[str]:
    """The option strings of ``probe <command>``, from the parser the CLI builds."""
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return {s for action in sub.choices[command]._actions for s in action.option_strings}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_config_field_has_a_flag_on_its_command(command):
    config = COMMANDS[command]
    leaves = add_config_arguments(argparse.ArgumentParser(), config).leaves
    assert {leaf.path for leaf in leaves} == set(config_fields(config))
    flags = command_flags(command)
    missing = [".".join(leaf.path) for leaf in leaves if leaf.flag not in flags]
    assert not missing, f"probe {command} has no flag for {missing}"


def test_probe_run_offers_every_extraction_sweep_and_report_option(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    shown = capsys.readouterr().out
    run_flags = command_flags("run")
    for config, exclude in ((ExtractConfig, ("model", "out", "checkpoint")), (SweepConfig, ())):
        for leaf in add_config_arguments(argparse.ArgumentParser(), config,
                                         exclude=exclude).leaves:
            assert leaf.flag in run_flags and leaf.flag in shown, leaf.flag
    for flag in ("--pool", "--threads", "--resume", "--allow-pickle", "--linear-c",
                 "--mlp-hidden", "--mlp-patience", "--report-probe"):
        assert flag in shown


def test_the_bf16_warmup_flag_is_three_way():
    """Unset keeps the automatic choice (None); the flag and its negation force either way."""
    parser = argparse.ArgumentParser()
    spec = add_config_arguments(parser, SweepConfig)
    argvs = ([], ["--linear-bf16-warmup"], ["--no-linear-bf16-warmup"])
    values = [config_from_arguments(spec, parser.parse_args(a)).linear.bf16_warmup for a in argvs]
    assert values == [None, True, False]


@pytest.mark.parametrize(
    ("config", "match"),
    [
        (ExtractConfig(out="o", pool="max"), "unknown pool 'max'"),
        (ExtractConfig(out="o", dtype="fp8"), "unknown dtype 'fp8'"),
        (ExtractConfig(out="o", device="tpu"), "unknown device 'tpu'"),
        (ExtractConfig(out="o", batch_size=0), "batch_size must be >= 1"),
        (ExtractConfig(out="o", threads=0), "threads must be >= 1"),
        (ExtractConfig(out="o", conditions=("full", "both")), "unknown condition 'both'"),
        (ExtractConfig(out="o", conditions=()), "no conditions"),
        (ExtractConfig(), "no store folder"),
        (SweepConfig(layers="10-20"), "bad layer spec '10-20'"),
        (SweepConfig(mlp_layers="3:1"), "empty layer range"),
        (SweepConfig(seeds=(41, 41)), "seeds must be distinct"),
        (SweepConfig(probes=("svm",)), r"unknown probe\(s\) \['svm'\]"),
        (SweepConfig(split="random"), "unknown split 'random'"),
        (SweepConfig(device="gpu"), "unknown device 'gpu'"),
        (SweepConfig(bootstrap=-1), "bootstrap must be >= 0"),
        (SweepConfig(linear=LinearSettings(C=0)), "linear C must be > 0"),
        (SweepConfig(mlp=MLPSettings(hidden=0)), "mlp hidden must be >= 1"),
        (ReportConfig(probe="svm"), "unknown probe 'svm'"),
        (RunConfig(out="o", control="tiny"), "control model must differ"),
        (RunConfig(out="o", control="c", text_baseline="c"), "text baseline must differ"),
        (ExtractConfig(out="o", image_transform="0x320"), "height and width must be at least 1"),
        (RunConfig(out="o", extract=ExtractConfig(pool="max")), "unknown pool"),
        (RunConfig(out="o", sweep=SweepConfig(probes=("mlp",))), "report's probe 'linear'"),
        (ExtractConfig(out="o", image_transform="psi0-post"), "now 'psi0-class-default'"),
        (RouterConfig(validation_phrasings=0), "validation_phrasings must be >= 1"),
        (RouterConfig(validation_seeds=()), "validation seeds must be distinct"),
    ],
)
def test_configs_are_validated_completely(config, match):
    with pytest.raises(ValueError, match=match):
        config.validate()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--layers", "10-20"], "bad layer spec '10-20'"),
        (["--layers", "9"], "layer 9 is out of range: model 'tiny' has hidden states 0..4"),
        (["--probes", "linear,mlp", "--mlp-layers", "0,5"], "layer 5 is out of range"),
        (["--seeds", "41,41"], "seeds must be distinct"),
        (["--pool", "max"], "invalid choice: 'max'"),
        (["--image-transform", "240-320"], "unknown image transform '240-320'; expected native"),
    ],
)
def test_probe_run_fails_in_one_line_before_any_extraction(tmp_path, tiny_env, capsys, flags,
                                                           message):
    out = tmp_path / "run"
    code = None
    try:
        code = main(["run", "--model", "tiny", "--out", str(out), *flags])
    except SystemExit as exit_info:  # argparse's own errors (a usage line, then the error)
        code = exit_info.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and (len(err) == 1 or err[0].startswith("usage:"))
    assert not out.exists()


def test_cli_run_reports_missing_checkpoints_and_bad_controls(tmp_path, capsys):
    out = str(tmp_path / "run")
    missing = str(tmp_path / "no-such-checkpoint")
    assert main(["run", "--model", "tiny", "--checkpoint", missing, "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("probe run: error:") and missing in err[0]
    assert main(["run", "--model", "tiny", "--control", "tiny", "--out", out]) == 2
    assert "control model must differ" in capsys.readouterr().err


def test_cli_extract_reports_bad_input_in_one_line(tmp_path, capsys):
    assert main(["extract", "--model", "nope", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "registry names: tiny" in err
    with pytest.raises(SystemExit) as exit_info:
        main(["extract", "--model", "tiny", "--out", str(tmp_path), "--conditions", "full,bogus"])
    assert exit_info.value.code == 2
    assert "unknown condition 'bogus'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_notebook_api_is_one_light_import():
    code = (
        "import sys, probing\n"
        "heavy = [m for m in ('torch', 'pandas', 'transformers', 'sklearn') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "from probing.results import SweepResult\n"
        "assert probing.SweepResult is SweepResult and callable(probing.sweep)\n"
        "verbs = {'open_store', 'extract_store', 'report', 'run', 'LinearProbe'}\n"
        "assert verbs <= set(dir(probing))\n"
        "try:\n"
        "    probing.no_such_verb\n"
        "except AttributeError as err:\n"
        "    assert 'no_such_verb' in str(err)\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


@pytest.mark.parametrize("flags", [
    ["--model", "no-such-model"],
    ["--model", "tiny", "--images", "no-such-folder"],  # fails inside, after the folder opened
])
def test_a_failed_probe_run_leaves_no_folder(tmp_path, tiny_env, capsys, flags):
    out = tmp_path / "runs" / "paper"
    assert main(["run", *flags, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("probe run: error: "), err
    assert "no-such" in err[0]
    assert not (tmp_path / "runs").exists()


def test_building_the_tiny_model_says_so_once_naming_the_folder(tmp_path, monkeypatch, capsys):
    """What the first `probe extract --model tiny` on a fresh cache prints before the build."""
    from probing.models import resolve_model

    monkeypatch.setenv("AFFPROBE_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "cache" / "models" / "tiny"
    assert resolve_model("tiny", progress=True).path == folder
    err = capsys.readouterr().err
    first = err.strip().splitlines()[0]
    assert first == f"building the tiny model 'tiny' in {folder} (once: later runs reuse it)"
    assert "build tiny model" in err and "files" in err  # the bar over its steps
    assert resolve_model("tiny", progress=True).path == folder
    assert capsys.readouterr().err == ""  # built: found, nothing said


def test_every_probe_command_has_a_description_and_progress_where_it_runs_long():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for name, command in sub.choices.items():
        assert command.description and len(command.description) > 40, name
    for name in ("extract", "sweep", "run", "demo"):
        assert "--no-progress" in command_flags(name), name
    for name in ("sweep", "report", "router"):
        assert "--overwrite" in command_flags(name), name
    extract = " ".join(sub.choices["extract"].description.split())
    assert "generic path" in extract and not extract.startswith("Run a Qwen3-VL")


@pytest.mark.slow
def test_probe_run_runs_again_on_its_own_folder(tmp_path, tiny_env, capsys):
    """`probe run` (and `probe demo`, the same pipeline) owns its sweep and report: run again,
    it keeps its complete store and writes the same sweep and report again."""
    from affprobe.synth import render_dataset

    images = render_dataset(tmp_path / "umd", 1, 1, height=60, width=80, progress=False)
    out = tmp_path / "run"
    argv = ["run", "--model", "tiny", "--images", str(images), "--per-category", "1",
            "--out", str(out), "--probes", "linear", "--layers", "last", "--seeds", "41",
            "--bootstrap", "0", "--permutations", "0", "--no-progress"]
    assert main(argv) == 0
    states = out / "stores" / "tiny" / "full.safetensors"
    stamp = states.stat().st_mtime_ns
    tables = {name: (out / "sweep" / name).read_bytes() for name in ("results.csv", "delta.csv")}
    report = (out / "REPORT.md").read_text()
    capsys.readouterr()
    assert main(argv) == 0, capsys.readouterr().err
    assert states.stat().st_mtime_ns == stamp  # the store is kept, not extracted again
    assert {name: (out / "sweep" / name).read_bytes() for name in tables} == tables
    assert (out / "REPORT.md").read_text() == report
