"""The paper's segmentation protocol as data: its settings and the runs they plan.

:class:`ProtocolConfig` is everything ``segment run`` does; :func:`plan` lists its trainings
(the decoder at each of ``seeds`` with normals; at ``ablation_seed`` without normals, with the
ViT-S/14-reg backbone (Sec. 6.3) and the DeepLabV3 control, Sec. 5-6) and its evaluations (each
training on the test split, and the ``ablation_seed`` run under each isolation regime of
Tab. 5). The normals audit of Sec. 4.3 (``normals_audit``, settings ``audit``) is the
protocol's other step. Running them is :func:`segmentation.protocol.run_protocol`'s job; this
module loads no model, so the command line builds its flags from it.

Example:
    >>> config = ProtocolConfig(data="/data/umd", out="runs/paper", isolation=("oracle",))
    >>> trainings, evaluations = plan(config)
    >>> [t.name for t in trainings]
    ['seed41', 'seed42', 'seed43', 'no-normals-seed42', 'vit-s-seed42', 'deeplabv3-seed42']
    >>> trainings[4].config.backbone
    'dinov2-small'
    >>> [e.folder.as_posix() for e in evaluations][-1]
    'runs/paper/eval/seed42-isolation-oracle'
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from affprobe.checkpoints import resolve_checkpoint
from affprobe.config import check_numbers, int_list, nested, option, split_list
from affprobe.distributed import env_world_size
from segmentation.config import (
    BACKBONES,
    DETECTORS,
    REGIMES,
    SEED_INTERVAL,
    SEGMENTERS,
    SMALL_BACKBONES,
    AuditConfig,
    EvalConfig,
    ReportConfig,
    TrainConfig,
)

#: The ViT-S ablation's training and evaluation folder names begin with it.
VIT_S = "vit-s"
MAIN_LABEL = "Ours (multi-task, w/ normals)"
NO_NORMALS_LABEL = "Ours (multi-task, w/o normals)"
VIT_S_LABEL = "Ours (multi-task, w/ normals, ViT-S)"
CONTROL_LABEL = "DeepLabV3 control"


@dataclass
class ProtocolConfig:
    """Everything ``segment run`` does; written into its ``run.json``.

    ``train`` holds the settings shared by every training (``run_protocol`` sets each run's
    ``data``, ``out``, ``seed``, ``arch`` and ``no_normals``, and the ViT-S run's ``backbone``),
    ``eval`` those of every evaluation (the split is the test split), ``audit`` those of the
    normals audit (its median filter and intrinsics are the trainings'), ``report`` those of
    the report.
    """

    data: str = option("", metavar="DIR", required=True,
                       help="UMD-layout folder (real UMD or affprobe synthetic scenes)")
    out: str = option("", metavar="DIR", required=True,
                      help="the run folder: train/, eval/ and report/")
    seeds: tuple[int, ...] = option((41, 42, 43), parse=int_list, metavar="LIST",
                                    help="seeds of the main model (reported as mean ± std)",
                                    interval=SEED_INTERVAL)
    ablation_seed: int = option(42, help="seed of the ablations (--no-normals, the DeepLabV3 "
                                         "control) and of the isolation evaluations",
                                interval=SEED_INTERVAL, metavar="SEED")
    skip_ablations: bool = option(False, help="train and evaluate the main model's seeds only "
                                              "(no --no-normals run, ViT-S run or DeepLabV3 "
                                              "control)")
    vit_s: bool = option(True, help="the backbone ablation (Sec. 6.3): the main model at "
                                    "--ablation-seed on the ViT-S/14-reg backbone, evaluated "
                                    "and reported beside the ViT-B run; --no-vit-s leaves it out")
    vit_s_backbone: str | None = option(
        None, metavar="NAME",
        help="the ablation's backbone (default: dinov2-small for --backbone dinov2-base, "
             "tiny-small for tiny; give it for any other --backbone)")
    normals_audit: bool = option(True, help="the normals audit (Sec. 4.3, the paper's 19.2 / 15.5 "
                                            "degrees) of --data, into the report; "
                                            "--no-normals-audit leaves it out")
    control_epochs: int | None = option(None, metavar="N", interval="[1, inf)",
                                        help="epochs of the DeepLabV3 control (default: --epochs)")
    isolation: tuple[str, ...] | None = option(
        None, parse=split_list, metavar="REGIME[,REGIME]",
        help=f"Tab. 5: also evaluate the seed-42 run with the object isolated, per regime "
             f"({', '.join(REGIMES)}; the paper's table is all three)")
    report_dir: str | None = option(None, metavar="DIR",
                                    help="where the report goes, written again on every run "
                                         "(default: OUT/report)")
    progress: bool = option(True, help="show progress bars")
    train: TrainConfig = nested(TrainConfig, prefix="",
                                exclude=("data", "out", "seed", "arch", "no_normals", "resume"))
    eval: EvalConfig = nested(lambda: EvalConfig(batch_size=8, device="auto"), prefix="",
                              exclude=("split", "isolation", "progress"))
    audit: AuditConfig = nested(AuditConfig, prefix="audit-",
                                exclude=("median", "intrinsics", "progress"))
    report: ReportConfig = nested(ReportConfig, prefix="report-")

    @property
    def report_folder(self) -> Path:
        return Path(self.report_dir) if self.report_dir else Path(self.out) / "report"

    @property
    def audit_config(self) -> AuditConfig:
        """The normals audit's settings: ``audit`` with the trainings' median filter and
        intrinsics, so it audits the supervision the runs train on."""
        return dataclasses.replace(self.audit, median=self.train.median,
                                   intrinsics=self.train.intrinsics, progress=self.progress)

    @property
    def small_backbone(self) -> str:
        """The ViT-S ablation's backbone: ``vit_s_backbone``, or the counterpart of the main
        one (:data:`~segmentation.config.SMALL_BACKBONES`)."""
        if self.vit_s_backbone:
            return self.vit_s_backbone
        backbone = self.train.backbone
        if backbone not in SMALL_BACKBONES:
            raise ValueError(f"the ViT-S ablation has no default backbone for --backbone "
                             f"{backbone}: give it with --vit-s-backbone NAME, or leave the "
                             "ablation out with --no-vit-s")
        return SMALL_BACKBONES[backbone]

    def validate(self) -> ProtocolConfig:
        """Check every setting and every planned training's config; return ``self``."""
        check_numbers(self)  # every number of every part, named by its flag, first
        if not (self.data and self.out):
            raise ValueError("data (--data, a UMD-layout folder) and out (--out, the run folder) "
                             "are required")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {list(self.seeds)}")
        unknown = sorted(set(self.isolation or ()) - set(REGIMES))
        if unknown:
            raise ValueError(f"unknown isolation regime {', '.join(unknown)}; expected some of "
                             f"{', '.join(REGIMES)}")
        if self.isolation and self.ablation_seed not in self.seeds:
            raise ValueError(f"isolation evaluates the seed-{self.ablation_seed} run: include "
                             f"{self.ablation_seed} in --seeds or choose --ablation-seed")
        if self.vit_s and not self.skip_ablations and self.small_backbone == self.train.backbone:
            raise ValueError(f"the ViT-S ablation's backbone {self.small_backbone} is the main "
                             "model's --backbone; give another with --vit-s-backbone, or leave "
                             "the ablation out with --no-vit-s")
        if self.control_epochs is not None and self.control_epochs < 1:
            raise ValueError(f"control_epochs must be >= 1, got {self.control_epochs}")
        if env_world_size() != 1:
            raise ValueError("segment run trains its runs one after another in one process; "
                             "run `segment train` under torchrun for DDP")
        trainings, evaluations = plan(self)
        for training in trainings:
            training.config.validate()
        for evaluation in evaluations:
            evaluation.config.validate()
        self.report.validate()
        if self.normals_audit:
            self.audit_config.validate()
        _check_isolation_models(self)
        _check_small_backbone(self, trainings)
        return self


@dataclass(frozen=True)
class Training:
    """One planned training run: its folder name, report label and config, and the title its
    printed lines start with (``seed 41``, ``DeepLabV3 control (seed 42)``, ...)."""

    name: str
    label: str
    config: TrainConfig
    title: str = ""

    @property
    def folder(self) -> Path:
        return Path(self.config.out)


@dataclass(frozen=True)
class Evaluation:
    """One planned evaluation: of ``training``, on the test split, under ``config``."""

    name: str
    training: Training
    config: EvalConfig
    folder: Path


def plan(config: ProtocolConfig) -> tuple[list[Training], list[Evaluation]]:
    """The trainings and evaluations of ``config``, in the order they run."""
    out = Path(config.out)

    def training(name: str, label: str, title: str, seed: int, **settings) -> Training:
        settings.setdefault("deeplab_weights", None)
        run = dataclasses.replace(config.train, data=config.data, out=str(out / "train" / name),
                                  seed=seed, resume=False, **settings)
        return Training(name, label, run, title)

    trainings = [training(f"seed{s}", MAIN_LABEL, f"seed {s}", s) for s in config.seeds]
    s = config.ablation_seed
    if not config.skip_ablations:
        trainings.append(training(f"no-normals-seed{s}", NO_NORMALS_LABEL,
                                  f"no-normals ablation (seed {s})", s, no_normals=True))
        if config.vit_s:
            trainings.append(training(f"{VIT_S}-seed{s}", VIT_S_LABEL,
                                      f"ViT-S ablation (seed {s})", s,
                                      backbone=config.small_backbone))
        trainings.append(training(
            f"deeplabv3-seed{s}", CONTROL_LABEL, f"DeepLabV3 control (seed {s})", s,
            arch="deeplabv3", no_normals=True,
            deeplab_weights=config.train.deeplab_weights,
            epochs=config.control_epochs or config.train.epochs))
    base = dataclasses.replace(config.eval, split="test", isolation="none",
                               isolation_fallback="raw", progress=config.progress)
    evaluations = [Evaluation(t.name, t, base, out / "eval" / t.name) for t in trainings]
    headline = next((t for t in trainings if t.name == f"seed{s}"), None)
    isolated = dataclasses.replace(base, isolation_fallback=config.eval.isolation_fallback)
    for regime in config.isolation or ():
        name = f"seed{s}-isolation-{regime}"
        evaluations.append(Evaluation(name, headline,
                                      dataclasses.replace(isolated, isolation=regime),
                                      out / "eval" / name))
    return trainings, evaluations


def is_vit_s(training: Training) -> bool:
    """Whether a planned training is the ViT-S ablation."""
    return training.name.startswith(f"{VIT_S}-")


def _check_small_backbone(config: ProtocolConfig, trainings: list[Training]) -> None:
    """The ViT-S ablation's backbone is found (offline) before any training starts."""
    small = next((t.config for t in trainings if is_vit_s(t)), None)
    if small is None or small.allow_download or BACKBONES.get(small.backbone, "") is None:
        return  # no ablation, a download allowed, or a backbone built locally
    resolve_checkpoint(BACKBONES.get(small.backbone) or small.backbone,
                       what="DINOv2 backbone of the ViT-S ablation (--vit-s-backbone; "
                            "--no-vit-s leaves the ablation out)", flag="--allow-download")


def _check_isolation_models(config: ProtocolConfig) -> None:
    """The isolation checkpoints are found (offline) before any training starts."""
    isolator = config.eval.isolator
    if not config.isolation or isolator.allow_download:
        return
    resolve_checkpoint(SEGMENTERS.get(isolator.segmenter, isolator.segmenter),
                       what="SAM segmenter", flag="--allow-download")
    if set(config.isolation) - {"oracle"}:
        resolve_checkpoint(DETECTORS.get(isolator.detector, isolator.detector),
                           what="Grounding DINO detector", flag="--allow-download")
