"""Where to act, from one instruction: the probe as a router, the decoder as the hand.

The top floor: the only package that imports both halves; nothing imports it (``probing`` and
``segmentation`` import neither it nor each other). :class:`Actor` answers
``act(image, instruction, depth=None)``; :func:`run_act_eval` scores it end to end on the
router's held-out instructions (synthetic scenes, or UMD with depth); :func:`answer_demo_query`
is the demo's answered query. See ``docs/act.md``.
"""

from __future__ import annotations

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first use, so ``import act`` and
#: ``affprobe --help`` stay light).
_EXPORTS: dict[str, str] = {
    "ActConfig": "act.config", "ActEvalConfig": "act.config", "ModelsConfig": "act.config",
    "ActResult": "act.actor", "Actor": "act.actor", "Query": "act.actor",
    "act": "act.answer", "load_actor": "act.answer",
    "act_queries": "act.queries", "read_queries": "act.queries",
    "DemoActConfig": "act.demo", "answer_demo_query": "act.demo",
    "run_act_eval": "act.evaluate", "summarise": "act.evaluate",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
