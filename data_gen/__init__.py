"""data_gen: driving-scene simulator, expert, ranked preference data and scene narration.

Subpackages: ``schema`` (scene, vocabulary, action text, dataset files), ``sim`` (the simulator,
the expert, the world), ``generation`` (candidates, rollouts, risk, ranked rows, the dataset card),
``narration`` (scene -> text), ``carla_bridge`` (CARLA and LMDrive -> scenes).

Pure numpy (+ ``datasets`` for export); never imports ``pldpo`` or torch.
"""
