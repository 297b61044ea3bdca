"""data_gen: driving-scene simulator, expert, ranked preference data and scene narration.

Pure numpy (+ ``datasets`` for export); never imports ``pldpo`` or torch.
"""
