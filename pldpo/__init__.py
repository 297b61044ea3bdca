"""pldpo: listwise Plackett-Luce DPO for driving language models."""

from pathlib import Path

__version__ = "0.1.0"

#: the YAML configs shipped with the package (``configs/`` at the repository root links here)
CONFIGS = Path(__file__).resolve().parent / "configs"
