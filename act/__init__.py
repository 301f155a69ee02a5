"""Where to act, from one instruction: the probe as a router, the decoder as the hand.

The top floor: the only package that imports both halves; nothing imports it (``probing`` and
``segmentation`` import neither it nor each other). :class:`Actor` answers
``act(image, instruction, depth=None)``; :func:`run_act_eval` scores it end to end on the
router's held-out instructions (synthetic scenes, or UMD with depth); :func:`answer_demo_query`
is the demo's answered query. See ``docs/act.md``.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module that defines it (imported on first use, so ``import act`` and
#: ``affprobe --help`` stay light).
_EXPORTS: dict[str, str] = {
    "ActConfig": "act.config", "ActEvalConfig": "act.config", "ModelsConfig": "act.config",
    "ActResult": "act.actor", "Actor": "act.actor", "Query": "act.actor",
    "act": "act.answer", "act_queries": "act.answer", "load_actor": "act.answer",
    "read_queries": "act.answer",
    "DemoActConfig": "act.demo", "answer_demo_query": "act.demo",
    "run_act_eval": "act.evaluate", "summarise": "act.evaluate",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'act' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
