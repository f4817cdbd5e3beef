"""Trajectory planning: per-joint minimum-jerk polynomial QPs in local normalised time.

Pure library: no server, thread or simulator. :class:`Planner` plans; :class:`Solution` says what
was found; :class:`Trajectory` evaluates the result at any time.
"""

from wosplan.planning.blas import limit_blas_threads
from wosplan.planning.inputs import InfeasiblePolicy
from wosplan.planning.limits import JointLimits, out_of_reach
from wosplan.planning.planner import Planner, Solution
from wosplan.planning.qp import QPStructure
from wosplan.planning.trajectory import Trajectory

__all__ = [
    "InfeasiblePolicy",
    "JointLimits",
    "Planner",
    "QPStructure",
    "Solution",
    "Trajectory",
    "limit_blas_threads",
    "out_of_reach",
]
