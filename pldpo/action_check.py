"""The generated-action check at its public path (``from pldpo.action_check import check_actions``).

The code lives in :mod:`pldpo.evaluation.action_check`; this module re-exports its public names.
"""

from pldpo.evaluation.action_check import *  # noqa: F403
from pldpo.evaluation.action_check import __all__  # noqa: F401
