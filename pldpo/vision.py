"""The visual prefix at its public path (``pldpo.vision.load_vision_policy``, ``VisionLMGenerator``, ...).

The code lives in :mod:`pldpo.training.vision`; this module re-exports its public names.
"""

from pldpo.training.vision import *  # noqa: F403
from pldpo.training.vision import __all__  # noqa: F401
