"""The demo's answered query: ``probe demo`` + ``segment demo`` joined by a router.

:func:`answer_demo_query` runs after both demos. It fits a router on the probing demo's ``tiny``
store at the layer chosen on validation phrasings (``probe router --layer best``), loads the
segmentation demo's seed-42 decoder (kept in the cache: :func:`segmentation.protocol.demo_run`),
and answers one held-out instruction (the router seed's phrase split) about a held-out synthetic
scene with its depth: the first pair of the evaluation, in its order, that the router routes
correctly and whose packet lands on the required part (else the first with any packet; else a mug).
It writes into ``reports/demo/act/`` (a folder of kind ``affprobe demo-act``):

    router/        the fitted router (a ``probe router`` folder)
    act.json       the answer (``affprobe act``'s record)
    overlay.png    the routed class's mask, contact point and normal on the image
    eval/          ``affprobe act-eval`` on the segmentation demo's test scenes
    ACT.md         the query, the answer, the evaluation table, and that the models are random

Every model here is random (tiny Qwen3-VL, tiny DINOv2): the answer shows the pipeline, not
what a trained VLA or decoder would say.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import pandas as pd

from act.answer import load_actor, record
from act.config import ActConfig, ActEvalConfig, ModelsConfig
from act.evaluate import eval_items, run_act_eval, summary_table
from affprobe.io import write_json, write_text
from affprobe.kinds import AFFPROBE_DEMO_ACT
from affprobe.runfolder import mark_folder, output_folder
from affprobe.umd import UMDDataset
from probing.config import RouterConfig
from probing.router import fit_router
from probing.store import open_store
from prompts import load_instructions
from prompts.splits import held_out_phrasings
from segmentation.evaluate import write_rgb_png
from segmentation.protocol import demo_run, demo_scenes

DEMO_NOTE = ("The demo's models are **random**: a tiny random Qwen3-VL (the probing demo's "
             "`tiny`) routes, and a decoder over a tiny random DINOv2 trained for a few CPU "
             "minutes on synthetic scenes (the segmentation demo's seed 42) answers where. The "
             "answer shows the pipeline end to end; it says nothing about Psi0, Qwen3-VL or "
             "DINOv2.")
#: The fallback query's pair: a held-out phrasing of it, shown with the first test frame of the
#: object.
DEMO_PAIR = ("mug", "contain")
DEMO_SEED = 42


@dataclasses.dataclass(frozen=True)
class DemoActConfig:
    """What ``affprobe demo-act`` reads and writes (written to its ``run.json``)."""

    report: str = "reports/demo"
    out: str = "reports/demo/act"
    segmenter: str = ""  # default: the segmentation demo's seed-42 run
    scenes: str = ""  # default: the segmentation demo's scenes
    evaluate: bool = True


def demo_query(scenes: str | os.PathLike[str], seed: int = DEMO_SEED) -> tuple[Any, Any]:
    """The fallback query: the first held-out phrasing of :data:`DEMO_PAIR` under ``seed`` and
    the first test frame of its object."""

    held = held_out_phrasings(seed)[DEMO_PAIR]
    instruction = next(i for i in load_instructions()
                       if (i.object, i.affordance) == DEMO_PAIR and i.phrasing in held)
    frames = UMDDataset(scenes).frames("test", [DEMO_PAIR[0]]) or \
        UMDDataset(scenes).frames(None, [DEMO_PAIR[0]])
    if not frames:
        raise FileNotFoundError(f"{scenes}: no {DEMO_PAIR[0]} frame to show")
    return frames[0], instruction


def chosen_query(scenes: str | os.PathLike[str], items: Any, seed: int) -> tuple[Any, Any, str]:
    """``(frame, instruction, why)``: the first evaluated pair (``act-eval``'s ``items``, same
    order as :func:`act.evaluate.eval_items`) routed correctly with its packet on the
    required part, else the first with any packet, else :func:`demo_query`."""

    rules = (("routed correctly, packet on the required part",
              items["routed_correct"] & items["on_part"]),
             ("with a packet", items["normal_error_deg"].notna()))
    for why, ok in rules:
        if ok.any():
            index = int(ok.to_numpy().argmax())
            item = eval_items(scenes, seed)[1][index]
            return item.frame, item.instruction, f"the first evaluated pair {why}"
    frame, instruction = demo_query(scenes, seed)
    return frame, instruction, "no evaluated pair has a packet; the first held-out mug query"


def _segmenter(config: DemoActConfig) -> Path:
    run = Path(config.segmenter) if config.segmenter else demo_run("seed42")
    if not (run / "best.safetensors").is_file():
        raise FileNotFoundError(f"the segmentation demo's decoder {run} is not trained yet; run "
                                "`segment demo` first")
    return run


def answer_demo_query(config: DemoActConfig | None = None) -> Path:
    """Fit the demo's router, answer its query, evaluate; returns ``ACT.md``."""


    config = config or DemoActConfig()
    report = Path(config.report)
    store = report / "stores" / "tiny"
    if not (store / "manifest.json").is_file():
        raise FileNotFoundError(f"{report} holds no probing demo (stores/tiny); run "
                                "`probe demo` first")
    segmenter = _segmenter(config)
    scenes = Path(config.scenes) if config.scenes else demo_scenes(progress=False)
    with output_folder(config.out, AFFPROBE_DEMO_ACT, overwrite=True) as out:
        router = fit_router(open_store(store), out / "router",
                            RouterConfig(layer="best", seed=DEMO_SEED), overwrite=True)
        models = ModelsConfig(vla=router.model, router=str(out / "router"),
                              segmenter=str(segmenter))
        evaluation = []
        if config.evaluate:
            summary = run_act_eval(ActEvalConfig(models=models, data=str(scenes)),
                                   out / "eval", note=DEMO_NOTE, overwrite=True)
            items = pd.read_csv(out / "eval" / "items.csv")
            frame, instruction, why = chosen_query(scenes, items, router.seed)
            evaluation = ["## End to end on the segmentation demo's test scenes", "",
                          summary_table(summary).markdown(), "", "Details: [eval/REPORT.md]"
                          "(eval/REPORT.md).", ""]
        else:
            frame, instruction = demo_query(scenes, router.seed)
            why = "the first held-out mug query"
        actor = load_actor(ActConfig(models=models))
        result = actor.act(frame.rgb_path, instruction.text, frame.depth_path, top_k=3)
        overlay = write_rgb_png(out / "overlay.png", actor.overlay(result, frame.rgb_path))
        write_json(out / "act.json", {**record(result, actor), "note": DEMO_NOTE,
                                      "files": {"overlay": str(overlay)}})
        lines = ["# The demo's answered query (affprobe act)", "", DEMO_NOTE, "",
                 f"Instruction (held out, seed {router.seed}): *{instruction.text}* "
                 f"(`{instruction.id}`, affordance `{instruction.affordance}`); chosen as {why}.",
                 "", f"Image: `{frame.rgb_path.name}` with its depth; router: {router.probe} "
                 f"probe at layer {router.layer} of `{router.model}` (phrase-split accuracy "
                 f"{100 * router.accuracy:.1f} %).", "", "```", result.summary(), "```", "",
                 "![the routed class's mask, contact point and normal](overlay.png)", "",
                 *evaluation]
        path = write_text(out / "ACT.md", "\n".join(lines))
        mark_folder(out, AFFPROBE_DEMO_ACT, config, instruction=instruction.id,
                    image=str(frame.rgb_path), models=actor.models)
    return path
