"""The folder kinds: which command made an output folder, each defined once.

Every output folder records the command that made it as ``kind`` in its ``run.json``
(:func:`affprobe.runfolder.mark_folder`); :func:`affprobe.runfolder.output_folder` lets a command
write only into a new or empty folder, or one of its own kind. :data:`FOLDER_KINDS` is the one
table of those kinds: what each folder holds, and whether running the command again on its own
folder resumes it. A leaf: it imports nothing else.

Example:
    >>> FOLDER_KINDS[PROBE_EXTRACT].holds
    'an activation store: per-condition states of one model (docs/store-format.md)'
    >>> check_kind("probe train")
    Traceback (most recent call last):
    ...
    LookupError: 'probe train' is not a folder kind (affprobe.kinds.FOLDER_KINDS)
"""

from __future__ import annotations

from dataclasses import dataclass

PROBE_EXTRACT = "probe extract"
PROBE_SWEEP = "probe sweep"
PROBE_REPORT = "probe report"
PROBE_RUN = "probe run"
PROBE_ROUTER = "probe router"
PROBE_CAUSAL = "probe causal"
SEGMENT_SYNTH = "segment synth"
SEGMENT_TRAIN = "segment train"
SEGMENT_EVAL = "segment eval"
SEGMENT_PREDICT = "segment predict"
SEGMENT_REPORT = "segment report"
SEGMENT_NORMALS = "segment normals"
SEGMENT_RUN = "segment run"
AFFPROBE_ACT = "affprobe act"
AFFPROBE_ACT_EVAL = "affprobe act-eval"
AFFPROBE_DEMO_ACT = "affprobe demo-act"

@dataclass(frozen=True)
class FolderKind:
    """What a kind of output folder holds, and how :func:`~affprobe.runfolder.output_folder`
    treats it.

    Every kind removes a folder its command created when the command fails before writing
    anything but ``run.json``."""

    holds: str
    #: Running the command again on a folder it made continues that run (a partial store, a
    #: training, a queries file); the other commands refuse such a folder unless told to
    #: replace its outputs (``--overwrite``).
    resumable: bool = False


#: Every folder kind: what its folder holds.
FOLDER_KINDS: dict[str, FolderKind] = {
    PROBE_EXTRACT: FolderKind(
        "an activation store: per-condition states of one model (docs/store-format.md)",
        resumable=True),
    PROBE_SWEEP: FolderKind("a layer sweep: probe accuracies per store, layer, seed and probe"),
    PROBE_REPORT: FolderKind("a report: tables and figures over sweep folders"),
    PROBE_RUN: FolderKind("the whole probing protocol: stores/, sweep/ and REPORT.md",
                         resumable=True),
    PROBE_ROUTER: FolderKind("a router: a linear probe on one layer of one store, its weights"),
    PROBE_CAUSAL: FolderKind("causal readouts: erasure and patching effects per layer and seed "
                             "(causal.csv, causal.png, REPORT.md)", resumable=True),
    SEGMENT_SYNTH: FolderKind("a synthetic set in the UMD layout, with exact normals"),
    SEGMENT_TRAIN: FolderKind("a training run: weights per epoch, metrics, the config",
                              resumable=True),
    SEGMENT_EVAL: FolderKind("an evaluation: per-image and summary scores"),
    SEGMENT_PREDICT: FolderKind("predictions: label maps, overlays and grasp packets per image"),
    SEGMENT_REPORT: FolderKind("a segmentation report: tables and figures over runs and "
                               "evaluations"),
    SEGMENT_NORMALS: FolderKind("surface normals computed from one depth image"),
    SEGMENT_RUN: FolderKind("the whole segmentation protocol: trainings, evaluations, the "
                            "report", resumable=True),
    AFFPROBE_ACT: FolderKind(
        "answers: act.json (one query) or answers.jsonl (a queries file), overlays"),
    AFFPROBE_ACT_EVAL: FolderKind(
        "the actor scored on held-out instructions over synthetic scenes"),
    AFFPROBE_DEMO_ACT: FolderKind(
        "the act demo: a router fitted, one query answered, an evaluation, ACT.md"),
}


def folder_kind_info(kind: str) -> FolderKind:
    """The :class:`FolderKind` of ``kind``; an unknown kind is a bug (``LookupError``)."""
    if kind not in FOLDER_KINDS:
        raise LookupError(f"{kind!r} is not a folder kind (affprobe.kinds.FOLDER_KINDS)")
    return FOLDER_KINDS[kind]


def check_kind(kind: str) -> str:
    """``kind`` if it is in :data:`FOLDER_KINDS`, else a ``LookupError``."""
    folder_kind_info(kind)
    return kind
