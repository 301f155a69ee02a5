"""The shared runtime: config-generated flags, tables, figures, devices and threads."""

from __future__ import annotations

import argparse
import csv
import io
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from PIL import Image

from affprobe.config import (
    Interval,
    add_config_arguments,
    check_numbers,
    config_fields,
    config_from_arguments,
    nested,
    option,
)
from affprobe.device import default_threads, resolve_device, torch_threads
from affprobe.distributed import init_distributed
from affprobe.figures import figure_and_axes, new_figure, save_figure
from affprobe.tables import Table, latex_escape


@dataclass
class Inner:
    hidden: int = option(512, help="hidden units")
    tol: float = option(1e-4, help="tolerance")


@dataclass
class Stage:
    device: str = option("cpu", help="device", choices=("cpu", "cuda", "auto"))
    threads: int | None = option(None, help="threads")


@dataclass
class Outer:
    name: str = option("tiny", help="model", required=True)
    seeds: tuple[int, ...] = option((41, 42, 43), help="seeds")
    probes: tuple[str, ...] = option(("linear",), help="probes")
    resume: bool = option(True, help="resume")
    allow: bool = option(False, help="allow")
    internal: str = option("x", help="not on the CLI", cli=False)
    mlp: Inner = nested(Inner)
    first: Stage = nested(Stage, prefix="")
    second: Stage = nested(Stage, prefix="")


def _parse(config, argv, **kw):
    parser = argparse.ArgumentParser(exit_on_error=False)
    spec = add_config_arguments(parser, config, **kw)
    return spec, config_from_arguments(spec, parser.parse_args(argv)), parser


def test_every_leaf_gets_a_flag_and_values_round_trip() -> None:
    spec, config, parser = _parse(
        Outer,
        ["--name", "psi0", "--seeds", "1,2", "--probes", "linear, mlp", "--no-resume",
         "--allow", "--mlp-hidden", "64", "--mlp-tol", "0.5", "--device", "auto", "--threads", "3"],
    )
    assert config == Outer(name="psi0", seeds=(1, 2), probes=("linear", "mlp"), resume=False,
                           allow=True, mlp=Inner(64, 0.5), first=Stage("auto", 3),
                           second=Stage("auto", 3))
    # Every leaf meant for the CLI is on the parser; the cli=False one is not.
    flags = {a for action in parser._actions for a in action.option_strings}
    paths = config_fields(Outer)
    assert ("internal",) not in paths and ("mlp", "hidden") in paths
    assert {leaf.flag for leaf in spec.leaves} <= flags
    assert len(spec.leaves) == len(paths)
    assert "--internal" not in flags and "--no-resume" in flags and "--no-allow" not in flags


def test_defaults_come_from_the_config_instance_and_required_flags_are_enforced() -> None:
    _, config, _ = _parse(Outer(seeds=(7,), mlp=Inner(hidden=8)), ["--name", "m"])
    assert config.seeds == (7,) and config.mlp.hidden == 8 and config.resume is True
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_config_arguments(parser, Outer)
    with pytest.raises(SystemExit):  # --name is required
        parser.parse_args([])
    with pytest.raises(argparse.ArgumentError, match="comma-separated integers"):
        parser.parse_args(["--name", "m", "--seeds", "4,x"])


def test_shared_flags_must_agree_and_exclusions_hold() -> None:
    @dataclass
    class Clash:
        a: Stage = nested(Stage, prefix="")
        b: Stage = nested(lambda: Stage(device="cuda"), prefix="")

    with pytest.raises(ValueError, match="--device is shared by a.device .* b.device"):
        add_config_arguments(argparse.ArgumentParser(), Clash)
    spec, config, _ = _parse(Outer, ["--name", "m"], exclude=("seeds",))
    assert "--seeds" not in spec.flags and config.seeds == (41, 42, 43)


def test_tables_render_the_same_cells_three_ways(tmp_path) -> None:
    cells = [["scoop_1", "60.72 ± 0.50"], ["a & b", "45% — 3°"]]
    table = Table(["Class", "Jaccard"], cells, caption="Per-class #1", align="lr")
    md = table.markdown().splitlines()
    assert md[1] == "|---|---:|" and md[2] == "| scoop_1 | 60.72 ± 0.50 |"
    assert list(csv.reader(io.StringIO(table.csv()))) == [["Class", "Jaccard"], *cells]
    tex = table.latex()
    assert r"\caption{Per-class \#1}" in tex and r"\begin{tabular}{lr}" in tex
    assert r"scoop\_1 & 60.72 $\pm$ 0.50 \\" in tex and r"a \& b & 45\% -- 3$^\circ$ \\" in tex
    # Every special character is escaped exactly once (the replacements are not re-escaped).
    assert latex_escape(r"\ & % $ # _ { }") == (
        r"\textbackslash{} \& \% \$ \# \_ \{ \}")
    written = table.write(tmp_path, "t", csv_text="x\n1\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.md", "t.tex"]
    assert written["csv"].read_text() == "x\n1\n"
    with pytest.raises(ValueError, match="row 0 has 1 cells, the header 2"):
        Table(["a", "b"], [["x"]])


def test_figures_draw_into_a_given_axes_and_save_atomically(tmp_path) -> None:
    fig, axes = new_figure(ncols=2)
    assert len(axes) == 2 and all(ax.get_figure() is fig for ax in axes)
    same, (ax,) = figure_and_axes(axes[1])
    assert same is fig and ax is axes[1]
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, tmp_path / "f.png", dpi=50)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size == (500, 180)
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]


def test_device_contract_and_thread_policy() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu'"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="torch sees no CUDA device"):
            resolve_device("cuda:1")
    cpu = torch.device("cpu")
    assert default_threads(cpu, 64) == 1 and default_threads(cpu, 2048) in (1, None)
    assert default_threads(torch.device("meta"), 64) is None
    before = torch.get_num_threads()
    with torch_threads(1) as n:
        assert n == 1 == torch.get_num_threads()
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="threads must be >= 1"), torch_threads(0):
        pass
    assert torch.get_num_threads() == before


def test_one_process_context_is_a_no_op() -> None:
    ctx = init_distributed(use_cuda=False)
    values = torch.tensor([1.0, 2.0])
    assert ctx.is_main and not ctx.is_distributed
    assert ctx.all_reduce(values, "sum") is values and np.allclose(values.numpy(), [1, 2])
    assert ctx.all_ok(False) is False
    ctx.barrier()
    ctx.close()


def test_check_numbers_refuses_non_finite_and_out_of_range_values_by_flag():
    @dataclass
    class Inner:
        intrinsics: tuple[float, ...] = option((525.0, 525.0), help="fx, fy",
                                               interval="(0, inf)")

    @dataclass
    class Outer:
        tau: float = option(0.5, help="threshold", interval="(0, 1)")
        epochs: int = option(3, help="epochs", interval="[1, 1000]")
        inner: Inner = field(default_factory=Inner)

    check_numbers(Outer())  # the defaults are in range
    check_numbers(Outer(tau=0.999, epochs=1000))  # closed end included
    for bad, match in [(Outer(tau=1.0), r"--tau: expected a number in \(0, 1\), got 1.0"),
                       (Outer(tau=0.0), "--tau"), (Outer(tau=float("inf")), "finite"),
                       (Outer(epochs=0), r"--epochs: expected a number in \[1, 1000\]"),
                       (Outer(inner=Inner((525.0, -1.0))), "--intrinsics.*got -1.0"),
                       (Outer(inner=Inner((float("nan"), 1.0))), "--intrinsics.*finite")]:
        with pytest.raises(ValueError, match=match):
            check_numbers(bad)
    assert 1e-300 in Interval.parse("(0, inf)") and 0.0 not in Interval.parse("(0, inf)")
    for text in ("0, 1", "(1, 0)", "(a, 1)", "[0; 1]"):
        with pytest.raises(ValueError, match="interval"):
            Interval.parse(text)
