"""The PL-DPO loss at its public path (``from pldpo.loss import pl_dpo_loss, reference_pl_loss``).

The code lives in :mod:`pldpo.training.loss`; this module re-exports its public names.
"""

from pldpo.training.loss import *  # noqa: F403
from pldpo.training.loss import __all__  # noqa: F401
