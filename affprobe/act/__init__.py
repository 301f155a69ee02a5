"""Where to act, from one instruction: the probe as a router, the decoder as the hand.

The only package that imports both halves (``probing`` and ``segmentation`` import neither it
nor each other). :class:`Actor` answers ``act(image, instruction, depth=None)``;
:func:`run_act_eval` scores it end to end on synthetic scenes; :func:`answer_demo_query` is the
demo's answered query. See ``docs/act.md``.
"""

from affprobe.act.actor import Actor, ActResult, Query
from affprobe.act.answer import act, act_queries, load_actor, read_queries
from affprobe.act.config import ActConfig, ActEvalConfig, ModelsConfig
from affprobe.act.demo import DemoActConfig, answer_demo_query
from affprobe.act.evaluate import evaluate, run_act_eval, summarise

__all__ = ["ActConfig", "ActEvalConfig", "ActResult", "Actor", "DemoActConfig", "ModelsConfig",
           "Query", "act", "act_queries", "answer_demo_query", "evaluate", "load_actor",
           "read_queries", "run_act_eval", "summarise"]
