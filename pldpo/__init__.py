"""pldpo: listwise Plackett-Luce DPO for driving language models.

Subpackages: ``training`` (config, data, log-probs, loss, model, the loop), ``evaluation``
(offline checks, closed loop, scores), ``commands`` (the ``pldpo`` subcommands); beside them
``safety``, ``carla_agent``, ``demo``, ``experiment`` and ``cli``.
"""

from pathlib import Path

__version__ = "0.1.0"

#: the YAML configs shipped with the package (``configs/`` at the repository root links here)
CONFIGS = Path(__file__).resolve().parent / "configs"
