"""pldpo: listwise Plackett-Luce DPO for driving language models.

Subpackages: ``training`` (config, data, log-probs, loss, model, the loop), ``evaluation``
(offline checks, closed loop, scores), ``pipelines`` (``demo`` and ``experiment``, apart from the library),
``commands`` (the ``pldpo`` subcommands); beside them ``policy`` (loading and greedy generation, below
training and evaluation), ``greedy_decode``, ``safety``, ``carla_agent`` and ``cli``. The config system and the
figure helper are in ``pldpo_core``, the package ``data_gen`` and ``pldpo`` both import.
"""

from pathlib import Path

__version__ = "0.1.0"

#: the YAML configs shipped with the package (``configs/`` at the repository root links here)
CONFIGS = Path(__file__).resolve().parent / "configs"
