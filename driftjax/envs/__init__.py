"""MJX tabletop benchmark: a primitive Panda, four LIBERO-style suites, scripted experts.

Public entry points (see docs/envs.md)::

    from driftjax.envs import make_suite, expert_init, expert_act
    suite = make_suite("spatial", image_size=64)
"""

from driftjax.envs.tabletop import SUITE_NAMES, Suite, TabletopState, TaskInfo, make_suite
from driftjax.envs.expert import expert_act, expert_init, rollout

__all__ = ["SUITE_NAMES", "Suite", "TabletopState", "TaskInfo", "make_suite", "expert_init", "expert_act",
           "rollout"]
