"""Generated-action risk at its public path (``from data_gen.action_risk import BranchPointScorer``).

The code lives in :mod:`data_gen.generation.action_risk`; this module re-exports its public names.
"""

from data_gen.generation.action_risk import *  # noqa: F403
from data_gen.generation.action_risk import __all__  # noqa: F401
