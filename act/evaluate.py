"""``affprobe act-eval``: the router and the decoder end to end, on scenes of known parts.

Every held-out instruction of the router's phrase split (the split ``router.json`` records:
:mod:`act.eval_rows`; 3 of each pair's 10 phrasings, never seen in fitting; another ``--seed``
is refused where its phrasings include any the router saw) is paired with ``frames`` frames of its
object in a UMD-layout folder: a synthetic set (:mod:`affprobe.synth`, exact part masks and
normals) or UMD with depth. For each pair the VLA + router routes to a class, the decoder's maps
collapse into that class's grasp packet, and three figures are scored:

* **routing accuracy**: the routed class is the instruction's affordance;
* **on-part rate**: the packet exists and its contact pixel ``u_c`` lies on a part of the
  instruction's affordance (the ground-truth label at ``u_c``); a missing packet is a miss;
* **normal error**: the angle between the packet's normal and the reference normal at ``u_c``
  (degrees; over the packets with a normal where the reference is defined): the exact normals of
  a synthetic set, else normals derived from depth as training derives them
  (:mod:`act.eval_normals`).

Each is also scored with an **oracle router** (the instruction's true affordance), which
isolates the decoder's share of the error. The decoder runs once per frame. A ``decode``
function may stand in for the decoder (``decode(dataset, frame) -> (probabilities [7, H, W],
normals [H, W, 3])``), e.g. the exact maps, which check the scoring: oracle-routed, they score
100 %, 100 % and 0 degrees against exact normals.

Outputs (a folder of kind ``affprobe act-eval``): ``items.csv`` (one row per pair),
``summary.json`` (with ``rows``: which phrasings and how many instructions and frames;
``layer_choice``: what the router's layer was chosen on; ``normals``: what the normal error is
measured against), ``act_eval.{md,csv,tex}`` (overall), ``act_eval_classes.{md,csv,tex}`` (per
affordance), ``act_eval.png`` and ``REPORT.md``.

Example (exact maps: the on-part point and the normal come straight from the ground truth):
    >>> import numpy as np
    >>> label = np.zeros((4, 4), np.uint8); label[1:3, 1:3] = 4
    >>> normals = np.zeros((4, 4, 3), np.float32); normals[..., 2] = -1
    >>> score_packet(exact_maps(label), normals, "contain", label, normals, 4, tau=0.5)
    (True, 0.0)
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from act.answer import check_parts, load_actor
from act.config import ActEvalConfig, check_frames
from act.eval_normals import NormalsReference, normals_reference
from act.eval_rows import (
    check_seed,
    check_unseen,
    layer_choice,
    router_split,
    rows_record,
    rows_sentence,
)
from affprobe.figures import figure_and_axes, save_figure
from affprobe.io import write_json, write_text
from affprobe.kinds import AFFPROBE_ACT_EVAL
from affprobe.runfolder import mark_folder, output_folder
from affprobe.tables import Table
from affprobe.taxonomy import AFFORDANCE_IDS, AFFORDANCES, NUM_AFFORDANCES
from affprobe.umd import UMDDataset
from prompts import load_instructions
from prompts.splits import held_out_phrasings
from segmentation.grasp import grasp_packet

NOTE_ORACLE = ("oracle router: the instruction's true affordance replaces the router's choice, "
               "so its row measures the decoder alone")


@dataclass(frozen=True)
class EvalItem:
    """One held-out instruction shown with one frame of its object."""

    frame: Any  # affprobe.umd.Frame
    instruction: Any  # prompts.Instruction


def eval_items(data: str | os.PathLike[str], seed: int, split: str = "test",
               frames: int = 1) -> tuple[Any, list[EvalItem]]:
    """The dataset and its pairs: each held-out instruction (phrase split of ``seed``) with the
    first ``frames`` frames of its object in ``split`` (``all``: every instance)."""

    check_frames(frames)
    dataset = UMDDataset(data)
    held = held_out_phrasings(seed)
    items = []
    for instruction in load_instructions():
        if instruction.phrasing not in held[(instruction.object, instruction.affordance)]:
            continue
        shown = dataset.frames(None if split == "all" else split, [instruction.object])
        items += [EvalItem(frame, instruction) for frame in shown[:frames]]
    if not items:
        raise ValueError(f"{data}: no {split} frames of any object of the prompt set; pass a "
                         "UMD-layout folder (a synthetic set, or UMD with depth) with those "
                         "objects")
    return dataset, items


@dataclass(frozen=True)
class EvalPlan:
    """What act-eval scores, checked before anything runs: the pairs, which rows they are,
    and the normals the packets' normals are compared with."""

    dataset: Any  # affprobe.umd.UMDDataset
    items: list[EvalItem]
    rows: dict[str, Any]  # act.eval_rows.rows_record
    reference: NormalsReference


def plan_eval(router: Any, data: str | os.PathLike[str], *, seed: int | None = None,
              split: str = "test", frames: int = 1, train_config: Any = None) -> EvalPlan:
    """The pairs of the router's held-out phrasings (``seed``: another phrase-split seed, refused
    where its phrasings include any the router saw) and their normals reference."""

    recorded = router_split(router)
    seed = recorded.seed if seed is None else check_seed(seed)
    dataset, items = eval_items(data, seed, split, frames)
    check_unseen([i.instruction for i in items], recorded, seed, router)
    reference = normals_reference(dataset, [i.frame for i in items], train_config)
    return EvalPlan(dataset, items, rows_record(items, recorded, seed, split, frames), reference)


def exact_maps(label: np.ndarray) -> np.ndarray:
    """The ``[7, H, W]`` maps of a perfect decoder: 1 on each class's ground-truth pixels."""
    label = np.asarray(label)
    return np.stack([(label == c).astype(np.float32) for c in range(1, NUM_AFFORDANCES + 1)])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two vectors in degrees (``atan2``: exact for equal directions)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def score_packet(probabilities: np.ndarray, normals: np.ndarray | None, task: str,
                 label: np.ndarray, true_normals: np.ndarray, required: int,
                 tau: float) -> tuple[bool, float | None]:
    """``(on_part, normal_error_deg)`` of ``task``'s packet against the ground truth:
    whether ``u_c`` lies on a part labelled ``required``, and the angle to the reference normal
    at ``u_c`` (None without a packet, a normal, or a reference normal there)."""

    packet = grasp_packet(probabilities, task, normals=normals, tau=tau)
    if not packet.found:
        return False, None
    u, v = packet.pixel
    on_part = bool(label[v, u] == required)
    exact = true_normals[v, u]
    if packet.normal is None or np.linalg.norm(exact) < 1e-6:
        return on_part, None
    return on_part, angle_deg(packet.normal, exact)


Decode = Callable[[Any, Any], tuple[np.ndarray, np.ndarray | None]]


def evaluate(actor: Any, data: str | os.PathLike[str], *, seed: int | None = None,
             split: str = "test", frames: int = 1, decode: Decode | None = None,
             ) -> pd.DataFrame:
    """One row per (held-out instruction, frame): the router's and the oracle's scores."""
    plan = plan_eval(actor.router, data, seed=seed, split=split, frames=frames,
                     train_config=actor.train_config)
    return score_plan(actor, plan, decode)


def _frame_truth(plan: EvalPlan, frame: Any) -> tuple[np.ndarray, np.ndarray]:
    """A frame's label map and reference normals, checked to be of one size."""
    label, normals = plan.dataset.read_label(frame), plan.reference.read(plan.dataset, frame)
    if normals.shape[:2] != label.shape:
        raise ValueError(f"frame {frame.instance}_{frame.frame}: its {plan.reference.source} "
                         f"normals are {normals.shape[1]}x{normals.shape[0]} but its label "
                         f"{frame.label_path} is {label.shape[1]}x{label.shape[0]}")
    return label, normals


def score_plan(actor: Any, plan: EvalPlan, decode: Decode | None = None, *,
               progress: bool = False) -> pd.DataFrame:
    """Score the plan's pairs (see :func:`evaluate`); the decoder runs once per frame. With
    ``progress``, a bar for the routing (per pair) and one for the scoring."""
    items = plan.items
    with tqdm(total=len(items), desc="route", unit="pair", disable=not progress) as bar:
        batches = []
        for k in range(0, len(items), actor.batch_size):
            batch = items[k : k + actor.batch_size]
            batches.append(actor.route([(str(i.frame.rgb_path), i.instruction.text)
                                        for i in batch])[0])
            bar.update(len(batch))
    probs = np.concatenate(batches)
    maps: dict[Any, tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]] = {}
    rows = []
    for item, row in tqdm(zip(items, probs, strict=True), total=len(items), desc="score",
                          unit="pair", disable=not progress):
        frame = item.frame
        if frame not in maps:
            if decode is not None:
                decoded = decode(plan.dataset, frame)
            else:
                prediction = actor.predict(plan.dataset.read_rgb(frame))
                decoded = (prediction.probabilities, prediction.normals)
            maps[frame] = (*decoded, *_frame_truth(plan, frame))
        probabilities, normals, label, true_normals = maps[frame]
        truth = item.instruction.affordance
        routed = actor.router.classes[int(np.argmax(row))]
        scores = {}
        for who, task in (("router", routed), ("oracle", truth)):
            scores[who] = score_packet(probabilities, normals, task, label, true_normals,
                                       AFFORDANCE_IDS[truth], actor.tau)
        rows.append({
            "instruction_id": item.instruction.id, "instruction": item.instruction.text,
            "object": item.instruction.object, "frame": f"{frame.instance}_{frame.frame}",
            "affordance": truth, "routed": routed,
            "p_true": float(row[list(actor.router.classes).index(truth)])
            if truth in actor.router.classes else 0.0,
            "routed_correct": routed == truth,
            "on_part": scores["router"][0], "normal_error_deg": scores["router"][1],
            "oracle_on_part": scores["oracle"][0],
            "oracle_normal_error_deg": scores["oracle"][1],
        })
    return pd.DataFrame(rows)


def summarise(items: pd.DataFrame) -> dict[str, dict[str, Any]]:
    """The three figures for the router and the oracle router (rates in %, angles in degrees)."""
    out = {}
    for who, prefix in (("router", ""), ("oracle", "oracle_")):
        errors = items[f"{prefix}normal_error_deg"].dropna().astype(float)
        routed = items["routed_correct"] if who == "router" else pd.Series(True, items.index)
        out[who] = {
            "queries": len(items),
            "routing_accuracy": 100.0 * float(routed.mean()),
            "on_part_rate": 100.0 * float(items[f"{prefix}on_part"].mean()),
            "normal_error_mean": float(errors.mean()) if len(errors) else None,
            "normal_error_median": float(errors.median()) if len(errors) else None,
            "normals_scored": len(errors),
        }
    return out


def _deg(value: float | None) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:.1f}"


def _notes(summary: dict[str, Any]) -> list[str]:
    """The oracle's note, and what the normal error is measured against (when known)."""
    normals = summary.get("normals")
    return [NOTE_ORACLE, *([normals["measured_against"]] if isinstance(normals, dict) else [])]


def summary_table(summary: dict[str, Any]) -> Any:
    """The overall table of a summary (:func:`summarise`, or :func:`run_act_eval`'s, whose
    ``normals`` adds what the normal error is measured against)."""
    rows = [[label, f"{s['routing_accuracy']:.1f}", f"{s['on_part_rate']:.1f}",
             _deg(s["normal_error_mean"]), _deg(s["normal_error_median"]),
             str(s["queries"]), str(s["normals_scored"])]
            for label, s in (("router", summary["router"]),
                             ("oracle router", summary["oracle"]))]
    return Table(["Routing", "Routing acc. (%)", "On part (%)", "Normal err. mean (°)",
                  "Normal err. median (°)", "Queries", "Normals scored"], rows,
                 caption="End-to-end: the router's held-out instructions",
                 align="lrrrrrr", notes=_notes(summary))


def class_table(items: pd.DataFrame, summary: dict[str, Any] | None = None) -> Any:
    """Per required affordance (the notes as :func:`summary_table`'s)."""
    rows = []
    for name in AFFORDANCES:
        part = items[items["affordance"] == name]
        if part.empty:
            continue
        rows.append([name, str(len(part)), f"{100 * part['routed_correct'].mean():.1f}",
                     f"{100 * part['on_part'].mean():.1f}",
                     f"{100 * part['oracle_on_part'].mean():.1f}",
                     _deg(part["normal_error_deg"].dropna().astype(float).mean()),
                     _deg(part["oracle_normal_error_deg"].dropna().astype(float).mean())])
    return Table(["Affordance", "Queries", "Routing acc. (%)", "On part (%)",
                  "On part, oracle (%)", "Normal err. (°)", "Normal err., oracle (°)"], rows,
                 caption="End-to-end by required affordance", align="lrrrrrr",
                 notes=_notes(summary or {}))


def plot_act_eval(items: pd.DataFrame, ax: Any = None) -> Any:
    """Per required affordance: the on-part rate (left) and the mean normal error (right),
    router vs oracle router."""

    fig, axes = figure_and_axes(ax, ncols=2, width=5.0, height=3.4)
    names = [a for a in AFFORDANCES if (items["affordance"] == a).any()]
    x = np.arange(len(names))
    groups = items.groupby("affordance")
    panels = (("on_part", "oracle_on_part", 100.0, "on part (%)",
               "packet's contact point on the required part"),
              ("normal_error_deg", "oracle_normal_error_deg", 1.0, "normal error (°)",
               "mean normal error at the contact point"))
    for axis, (mine, oracle, scale, label_y, title) in zip(axes, panels, strict=True):
        for offset, column, label in ((-0.2, mine, "router"), (0.2, oracle, "oracle router")):
            values = np.array([scale * groups.get_group(a)[column].dropna().astype(float).mean()
                               for a in names])
            axis.bar(x + offset, np.nan_to_num(values), width=0.4, label=label)
            for i in np.flatnonzero(np.isnan(values)):  # nothing to average: not a 0 bar
                axis.text(x[i] + offset, 0, "n/a", rotation=90, ha="center", va="bottom",
                          fontsize=7, color="0.4")
        axis.set_xticks(x, names, rotation=45, ha="right")
        axis.set_ylabel(label_y)
        axis.set_title(title, fontsize="medium")
    axes[0].set_ylim(0, 100)
    axes[0].legend(fontsize="small")
    return fig


def run_act_eval(config: ActEvalConfig, out: str | os.PathLike[str], *,
                 decode: Decode | None = None, note: str = "",
                 overwrite: bool = False) -> dict[str, Any]:
    """``affprobe act-eval``: score, and write the report folder ``out`` (an earlier report
    there is replaced only with ``overwrite``); returns the summary (:func:`summarise`'s, with
    ``seed``, ``rows``, ``layer_choice`` and ``normals``)."""

    config.validate()
    UMDDataset(config.data)  # a missing data folder: one error, before any output
    router, train_config = check_parts(config)
    plan = plan_eval(router, config.data, seed=config.seed, split=config.split,
                     frames=config.frames, train_config=train_config)
    with output_folder(out, AFFPROBE_ACT_EVAL, overwrite=overwrite) as folder:
        actor = load_actor(config)
        items = score_plan(actor, plan, decode, progress=config.models.progress)
        summary = {**summarise(items), "seed": plan.rows["seed"], "rows": plan.rows,
                   "layer_choice": layer_choice(actor.router),
                   "normals": plan.reference.record()}
        write_text(folder / "items.csv", items.to_csv(index=False))
        overall, classes = summary_table(summary), class_table(items, summary)
        overall.write(folder, "act_eval")
        classes.write(folder, "act_eval_classes")
        save_figure(plot_act_eval(items), folder / "act_eval.png")
        write_json(folder / "summary.json", {**summary, "models": actor.models})
        write_text(folder / "REPORT.md", _report(summary, plan, config, overall, classes, note))
        mark_folder(folder, AFFPROBE_ACT_EVAL, config, seed=plan.rows["seed"],
                    summary=summary, models=actor.models)
    return summary


def _report(summary: dict[str, Any], plan: EvalPlan, config: ActEvalConfig, overall: Any,
            classes: Any, note: str) -> str:
    """``REPORT.md``: which rows, what the layer was chosen on, what the normals are."""
    choice = summary["layer_choice"]
    lines = ["# End-to-end evaluation (affprobe act-eval)", ""]
    if note:
        lines += [note, ""]
    lines += [f"{rows_sentence(plan.rows, config.data)}.", "",
              f"Router layer {choice['layer']}; how it was chosen: {choice['chosen_on']}", "",
              plan.reference.describe(), "",
              overall.markdown(), *[f"_{n}_" for n in overall.notes], "",
              classes.markdown(), "", "![on-part rate and normal error](act_eval.png)", ""]
    return "\n".join(lines)
