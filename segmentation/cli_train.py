"""``segment train``, ``segment normals``, ``segment normals-audit``, ``segment curves``.

Thin wrappers over :func:`segmentation.trainer.train` (with ``--resume``, from
:func:`segmentation.run_config.stored_config`), :func:`segmentation.normals_writer.write_normals`,
:func:`segmentation.normals.audit_dataset` and :func:`segmentation.plots.plot_curves`. Their
settings' flags are generated from :class:`~segmentation.config.TrainConfig`,
:class:`~segmentation.config.NormalsConfig` and :class:`~segmentation.config.AuditConfig`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from affprobe.cli_util import add_overwrite_flag, add_progress_flag, given, record_given
from affprobe.config import ConfigSpec, add_config_arguments, config_from_arguments
from affprobe.distributed import is_main_process
from affprobe.io import write_json
from segmentation.config import AuditConfig, DataConfig, ModelConfig, NormalsConfig, TrainConfig
from segmentation.run_config import stored_config


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the decoder over frozen DINOv2 (Tab. 1 defaults)",
        description="Train on a UMD-layout folder; torchrun --nproc_per_node N runs it with DDP. "
        "With --resume, the flags not given keep the stored run's values.",
    )
    # One flag group per part of the config: the run's own settings, then DataConfig's and
    # ModelConfig's (the fields TrainConfig inherits).
    parts = {"run": TrainConfig, "data": DataConfig, "model": ModelConfig}
    names = {title: {f.name for f in dataclasses.fields(cls)} for title, cls in parts.items()}
    names["run"] -= names["data"] | names["model"]
    spec = ConfigSpec(TrainConfig, [])
    groups = {title: p.add_argument_group(title) for title in parts}
    for title, own in names.items():
        others = set().union(*names.values()) - own
        spec.leaves += add_config_arguments(groups[title], TrainConfig, exclude=others).leaves
    groups["run"].add_argument("--stop-after", type=int, metavar="EPOCH",
                               help="stop after this epoch (continue later with --resume) "
                                    "(default: train every epoch of the schedule)")
    add_progress_flag(groups["run"])  # the per-epoch lines print either way
    _defaults_on_resume(p, spec)
    p.set_defaults(func=_train, spec=spec)

    n = subparsers.add_parser(
        "normals",
        help="surface normals from a depth PNG (colour PNG + .npy)",
        description="Normals from depth (Sec. 4.3): 5-px median that keeps holes, cross product "
        "of finite differences, oriented towards the camera.",
    )
    n.add_argument("depth", metavar="FILE", help="uint16 millimetre depth PNG (UMD layout)")
    n.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_overwrite_flag(n)
    n.set_defaults(func=_normals, spec=add_config_arguments(n, NormalsConfig))

    a = subparsers.add_parser(
        "normals-audit",
        help="audit depth-derived normals (raw vs filtered; vs exact if synthetic)",
        description="Audit the normals computed from depth (Sec. 4.3) on a sample of a UMD "
        "folder's frames: the neighbour consistency of the raw and the median-filtered field "
        "and, for a synthetic set, their angular error against its exact normals. Prints the "
        "figures; --out FILE also writes them as JSON (for segment report --normals-audit).",
    )
    a.add_argument("--data", required=True, metavar="DIR", help="UMD-layout folder")
    a.add_argument("--out", metavar="FILE",
                   help="write the figures as JSON to this file (default: print only)")
    a.set_defaults(func=_audit, spec=add_config_arguments(a, AuditConfig))

    c = subparsers.add_parser(
        "curves", help="Fig. 2 validation curves of one or more runs",
        description="Draw Fig. 2 (validation loss, mean IoU at 0.5 and the normal angular "
        "error against the epoch) of one or more training runs, each from its metrics.csv, "
        "into one PNG file; a run is labelled by its folder's name.")
    c.add_argument("runs", nargs="+", metavar="DIR",
                   help="training run folders (each with metrics.csv)")
    c.add_argument("--out", required=True, metavar="FILE", help="the PNG file to write")
    c.set_defaults(func=_curves)


def _defaults_on_resume(parser: argparse.ArgumentParser, spec: ConfigSpec) -> None:
    """Record which generated flags are given (:func:`affprobe.cli_util.record_given`), and
    say in each one's help that --resume keeps the run's value when it is not."""
    dests = {leaf.dest for leaf in spec.leaves}
    record_given(parser, dests)
    for action in parser._actions:
        if action.dest not in dests:
            continue
        if action.dest in ("out", "resume") or action.help is None:
            continue
        if "(default: " in action.help:
            action.help = action.help.replace("(default: ", "(default: the run's value with "
                                              "--resume, else ", 1)
        else:
            action.help += " (default: the run's value with --resume)"


def train_config(spec: ConfigSpec, args: argparse.Namespace) -> TrainConfig:
    """The config of ``segment train``: the defaults (or, with ``--resume``, the stored run's
    settings, :func:`segmentation.run_config.stored_config`), overridden by the flags given."""
    base = stored_config(args.out) if args.resume is True else TrainConfig()
    filled = argparse.Namespace(**vars(args))
    for leaf in spec.leaves:
        if leaf.dest not in given(args):
            value = base
            for name in leaf.path:
                value = getattr(value, name)
            setattr(filled, leaf.dest, value)
    return config_from_arguments(dataclasses.replace(spec, config=base), filled)


def _train(args: argparse.Namespace) -> int:
    from segmentation.trainer import train  # lazy: torch; keeps `segment --help` fast

    config = train_config(args.spec, args)
    run_dir = train(config, progress=args.progress, stop_after=args.stop_after)
    if is_main_process():
        print(f"run folder: {run_dir}")
    return 0


def _normals(args: argparse.Namespace) -> int:
    from segmentation.normals_writer import write_normals  # lazy: numpy and PIL, as above

    written = write_normals(args.depth, args.out, config_from_arguments(args.spec, args),
                            overwrite=args.overwrite)
    print(
        f"{written.png}: {written.valid_fraction:.1%} of pixels have a normal; "
        f"neighbour consistency {written.consistency_deg:.2f} deg"
    )
    return 0


def _audit(args: argparse.Namespace) -> int:
    from segmentation.normals import audit_dataset  # lazy: numpy, as above

    result = audit_dataset(args.data, config_from_arguments(args.spec, args))
    for key, value in result.items():
        print(f"{key}: {value:.2f}" if isinstance(value, float) else f"{key}: {value}")
    if args.out:
        write_json(args.out, result)
    return 0


def _curves(args: argparse.Namespace) -> int:
    from segmentation.plots import plot_curves  # lazy: numpy and matplotlib, as above

    plot_curves([Path(r) / "metrics.csv" for r in args.runs],
                labels=[Path(r).name for r in args.runs], path=args.out)
    print(f"wrote {args.out}")
    return 0
