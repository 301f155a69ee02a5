"""The paper's segmentation protocol in one resumable call: ``segment run`` and ``segment demo``.

``run_protocol(ProtocolConfig(data=..., out=...))`` (the settings and their :func:`plan` are
:mod:`segmentation.plan`'s) trains the paper's six runs (the decoder at seeds 41/42/43 with
normals; at seed 42 ``--no-normals``, the ViT-S backbone and the DeepLabV3 control, Sec. 5-6),
evaluates each on the test split (and, with ``isolation``, seed 42 under each isolation regime,
Tab. 5), audits the depth-derived normals of ``data`` (Sec. 4.3), and writes the report:
Tab. 1-5, the backbone ablation, the normals audit, Fig. 2-4 and ``REPORT.md``. Layout of
``out``::

    out/run.json                kind "segment run": this ProtocolConfig and the plan
    out/evaluated.json          which weights (SHA-256, epoch) and settings each finished
                                evaluation scored, and the SHA-256 of its summary.json
    out/normals-audit.json      the audit's settings and figures
    out/train/<name>/           a `segment train` run folder each: seed41, seed42, seed43,
                                no-normals-seed42, vit-s-seed42, deeplabv3-seed42
    out/eval/<name>/            a `segment eval` folder each (test split), and
                                seed42-isolation-<regime>/ with isolation
    out/report/                 a `segment report` folder (or ``report_dir``)

Every setting is validated, and every training config with it, before anything is written or
loaded. A rerun after a kill at any point resumes: finished trainings are skipped, a partial
one continues from its last committed epoch (:mod:`segmentation.epochs`: the weights end
bit-identical on CPU to an uninterrupted run's), finished evaluations of the same weights and
settings are skipped, as is an audit recorded with the same settings, and the report is written
again, so the outputs equal an uninterrupted run's. A training folder holding a run of other
settings is refused by name.

``demo()`` runs the same protocol on synthetic scenes (rendered into the cache on first use)
with the tiny random backbone on CPU; its trained runs stay in the cache
(:func:`demo_config` ``.out``) and its report goes to ``reports/segmentation-demo/``.

Example:
    >>> config = demo_config()
    >>> [t.name for t in plan(config)[0]]
    ['seed41', 'seed42', 'seed43', 'no-normals-seed42', 'vit-s-seed42', 'deeplabv3-seed42']
    >>> plan(config)[0][4].config.backbone
    'tiny-small'
    >>> demo_run("seed42").relative_to(config.out).as_posix()
    'train/seed42'
    >>> run_protocol(ProtocolConfig(data="/data/umd", out="runs/paper"))  # doctest: +SKIP
    PosixPath('runs/paper/report/REPORT.md')
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from affprobe.errors import CorruptFileError, FolderOwnershipError
from affprobe.io import cache_dir, read_json, sha256_json, write_json
from affprobe.kinds import SEGMENT_REPORT, SEGMENT_RUN, SEGMENT_TRAIN
from affprobe.records import require
from affprobe.runfolder import (
    folder_kind,
    is_within,
    mark_folder,
    output_folder,
    read_run_record,
)
from affprobe.synth import render_dataset
from segmentation.config import EvalConfig, IsolationConfig, ReportConfig, TrainConfig, weights_file
from segmentation.epochs import current
from segmentation.eval_records import (
    KEY_FIELDS,
    check_recorded_summary,
    evaluation_entry,
    read_evaluated,
)
from segmentation.evaluate import evaluate_checkpoint
from segmentation.normals import audit_dataset
from segmentation.plan import Evaluation, ProtocolConfig, Training, is_vit_s, plan
from segmentation.report import write_report
from segmentation.run_config import changed_settings, read_run_config
from segmentation.trainer import train

#: In ``out``: the weights and settings each finished evaluation scored (see :func:`_evaluate`).
EVALUATED = "evaluated.json"
#: In ``out``: the normals audit's settings and figures (see :func:`_audit`).
AUDITED = "normals-audit.json"


def _finished(training: Training) -> bool:
    """True when ``training``'s folder holds the whole run; a run of other settings is refused."""
    folder = training.folder
    if not folder.is_dir() or folder_kind(folder) != SEGMENT_TRAIN:
        return False
    stored, info = read_run_config(folder)
    differ = changed_settings(stored, training.config)
    if differ:
        raise ValueError(f"{folder} holds a training with other settings ({differ}); choose "
                         "another --out, or delete that folder to train it again")
    committed = current(folder)
    epochs = training.config.epochs
    done = require(info, "epochs_done", int, folder / "run.json", optional=True,
                   interval="[0, inf)", fix=f"restore it, or delete {folder} to train it again")
    return committed is not None and committed.epoch >= epochs and (done or 0) >= epochs


def _train(training: Training, progress: bool) -> None:
    if _finished(training):
        print(f"{training.title}: {training.folder} trained, skipped", flush=True)
        return
    started = training.folder.is_dir() and read_run_record(training.folder) is not None
    train(dataclasses.replace(training.config, resume=started), progress=progress,
          label=training.title)


def _weights_digest(evaluation: Evaluation) -> str:
    committed = current(evaluation.training.folder)
    name = weights_file(evaluation.config.weights)
    return committed.sha256[name] if committed is not None else ""


def _evaluate(evaluation: Evaluation, out: Path, data: str) -> None:
    """Evaluate unless the folder holds a finished evaluation of the same weights and settings
    whose ``summary.json`` is the one recorded (``evaluated.json``, written once the summary
    is: the digests of the weights and settings, the epoch, the summary's SHA-256). An edited
    ``summary.json`` is refused; weights that are not the committed epoch's are refused by
    :func:`~segmentation.evaluate.evaluate_checkpoint` before it scores them."""
    record = out / EVALUATED
    done = read_evaluated(record)
    settings = dataclasses.replace(evaluation.config, progress=True, device="cpu")
    if settings.isolation == "none":  # the isolation models play no part
        settings = dataclasses.replace(settings, isolator=IsolationConfig())
    key = {"weights": _weights_digest(evaluation), "config": sha256_json(settings)}
    summary = evaluation.folder / "summary.json"
    entry = done.get(evaluation.name)
    if (summary.is_file() and entry is not None and "summary" in entry
            and {k: entry[k] for k in KEY_FIELDS} == key):
        check_recorded_summary(entry, summary, record)
        print(f"{evaluation.folder}: evaluated, skipped", flush=True)
        return
    result = evaluate_checkpoint(evaluation.training.folder, data, evaluation.folder,
                                 evaluation.config, overwrite=True)  # the run's own folder
    if read_run_record(evaluation.folder).get("weights_sha256") != key["weights"]:  # changed
        raise CorruptFileError(
            f"{evaluation.training.folder / weights_file(evaluation.config.weights)}: changed "
            f"while {evaluation.folder} was evaluated; run the same command again")
    write_json(record, {**done, evaluation.name: evaluation_entry(key, result.summary, summary)})


def _audit(config: ProtocolConfig, out: Path) -> dict:
    """The normals audit of ``config.data``, unless ``normals-audit.json`` holds one of the same
    data and settings; returns its figures."""
    record = out / AUDITED
    settings = dataclasses.replace(config.audit_config, progress=True)
    key = sha256_json({"data": config.data, "audit": settings})
    if record.is_file():
        done = read_json(record, fix=f"delete it; the audit of {out} is then redone")
        if done.get("key") == key:
            print(f"{record}: audited, skipped", flush=True)
            return done["result"]
    result = audit_dataset(config.data, config.audit_config)
    write_json(record, {"key": key, "data": config.data, "config": settings, "result": result})
    return result


def run_protocol(config: ProtocolConfig, *, progress: bool | None = None) -> Path:
    """Train, evaluate, audit and report (see the module docstring); return the path of
    REPORT.md.

    ``progress`` overrides ``config.progress``.
    """
    if progress is not None:
        config = dataclasses.replace(config, progress=progress)
    config.validate()
    check_report_folder(config)
    trainings, evaluations = plan(config)
    with output_folder(config.out, SEGMENT_RUN) as out:
        mark_folder(out, SEGMENT_RUN, config,
                    trainings={t.name: str(t.folder) for t in trainings},
                    evaluations={e.name: str(e.folder) for e in evaluations},
                    report=str(config.report_folder))
        for training in trainings:
            _train(training, config.progress)
        for evaluation in evaluations:
            _evaluate(evaluation, out, config.data)
        audit = _audit(config, out) if config.normals_audit else None
        written = _report(config, trainings, evaluations, audit)
    return written["REPORT.md"]


def check_report_folder(config: ProtocolConfig) -> None:
    """The report folder is the run's own, which every run writes again: inside the run
    folder, new, or a report of this protocol's evaluations: each one it records is inside the
    run folder, or is an ``eval/<name>`` folder of one of the planned evaluations (the run
    folder moved or copied, the committed demo report regenerated on another machine). A report
    of other evaluations is refused, before any training (``output_folder`` judges a folder of
    another command)."""
    folder, out = config.report_folder.absolute(), Path(config.out).absolute()
    if is_within(folder, out) or not folder.is_dir() or folder_kind(folder) != SEGMENT_REPORT:
        return
    runs = (read_run_record(folder) or {}).get("runs")
    recorded = [Path(d).absolute() for dirs in (runs.values() if isinstance(runs, dict) else ())
                if isinstance(dirs, list) for d in dirs if isinstance(d, str)]
    names = {e.name for e in plan(config)[1]}

    def planned(path: Path) -> bool:
        return is_within(path, out) or (path.parent.name == "eval" and path.name in names)

    if recorded and all(map(planned, recorded)):
        return
    raise FolderOwnershipError(
        f"report folder {config.report_folder} holds a `{SEGMENT_REPORT}` of evaluations "
        f"outside {config.out}; choose another --report-dir, or delete that folder")


def _report(config: ProtocolConfig, trainings: list[Training], evaluations: list[Evaluation],
            audit: dict | None) -> dict[str, Path]:
    """The report of the protocol's evaluations: Tab. 2-4 of the plain ones but the ViT-S run's,
    Tab. 5 of the isolated ones, the backbone ablation of the seed-42 and ViT-S runs, Tab. 1 of
    every training."""
    plain = [e for e in evaluations if e.config.isolation == "none" and not is_vit_s(e.training)]
    runs: dict[str, list[Path]] = {}
    for evaluation in plain:
        runs.setdefault(evaluation.training.label, []).append(evaluation.folder)
    trained: dict[str, list[Path]] = {}
    for training in trainings:
        trained.setdefault(training.label, []).append(training.folder)
    backbones: dict[str, Path] = {}
    for evaluation in evaluations:
        if evaluation.name == f"seed{config.ablation_seed}":
            backbones["vit-b"] = evaluation.folder
        elif is_vit_s(evaluation.training) and evaluation.config.isolation == "none":
            backbones["vit-s"] = evaluation.folder
    return write_report(
        runs, config.report_folder, trainings=trained,
        isolation={e.config.isolation: e.folder for e in evaluations
                   if e.config.isolation != "none"},
        backbones=backbones if "vit-s" in backbones else None,
        normals_audit=None if audit is None else {**audit,
                                                  "normals_source": config.train.normals_source},
        examples_from=plain[0].folder, config=config.report,
        overwrite=True)  # the run's own report, written again on every run


# --- the demo -------------------------------------------------------------------------------

#: The demo's scenes: every category, 2 instances (train / test) x 4 frames at 120 x 160.
DEMO_SCENES = dict(instances_per_category=2, frames_per_instance=4, seed=0, height=120,
                   width=160)
DEMO_NOTE = ("Demo: the protocol on synthetic scenes with random tiny DINOv2 backbones "
             "(hidden size 32; 16 for the ViT-S ablation) on CPU. It shows the pipeline end to "
             "end; its numbers say nothing about DINOv2 or UMD.")


def _scenes_root() -> Path:
    return cache_dir() / f"segmentation-demo-scenes-{sha256_json(DEMO_SCENES)[:8]}"


def demo_scenes(progress: bool = False) -> Path:
    """The demo's synthetic set in the cache, rendered on first use (``DEMO_SCENES``)."""
    root = _scenes_root()
    if not (root / "run.json").is_file():
        try:
            render_dataset(root, progress=progress, **DEMO_SCENES)
        except (FileExistsError, OSError):  # another process rendered it first
            if not (root / "run.json").is_file():
                raise
    return root


def demo_config(report_dir: str | os.PathLike[str] = "reports/segmentation-demo"
                ) -> ProtocolConfig:
    """The demo: the tiny backbone under a narrow decoder, 112-pixel crops at 56, 10 epochs
    (2 for the DeepLabV3 control), on CPU. Its ``out`` is a cache folder named by a digest of
    the settings of its trainings and evaluations, so a changed setting trains anew."""
    train = TrainConfig(
        backbone="tiny", crop=112, size=56, epochs=10, batch_size=8, lr=2e-3,
        warmup_epochs=1.0, num_workers=0, device="cpu", normals_source="file", curves=False,
        detail_channels=(16, 32, 32, 48), proj_channels=16, fusion_channels=48,
        decoder_channels=(48, 32, 32, 16), normal_hidden=8)
    config = ProtocolConfig(
        data=str(_scenes_root()), out="", control_epochs=2, report_dir=str(report_dir),
        train=train,
        eval=EvalConfig(batch_size=8, device="cpu", examples=6),
        report=ReportConfig(title="Segmentation demo report", note=DEMO_NOTE))
    key = sha256_json(dataclasses.replace(config, report_dir=None, report=ReportConfig()))[:12]
    return dataclasses.replace(config, out=str(cache_dir() / "segmentation-demo" / key))


def demo_run(name: str = "seed42") -> Path:
    """The folder of one of the demo's training runs (``seed42``, ``no-normals-seed42``, ...)."""
    return Path(demo_config().out) / "train" / name


def demo(report_dir: str | os.PathLike[str] = "reports/segmentation-demo", *,
         progress: bool = True) -> Path:
    """Render the scenes if needed and run the demo; returns its REPORT.md."""
    demo_scenes(progress=progress)
    return run_protocol(demo_config(report_dir), progress=progress)
