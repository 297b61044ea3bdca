"""pldpo: listwise Plackett-Luce DPO for driving language models."""

__version__ = "0.1.0"
