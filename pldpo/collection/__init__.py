"""On-policy preference data: the policy drives routes in the one world and its own branch points are ranked.

``pldpo.collection.collect`` (the command ``pldpo collect``), ``pldpo.collection.config`` (its settings),
``pldpo.collection.policy_source`` (which policy a ``--policy`` folder names). The ranking at a branch point is
data generation's (``data_gen.generation.on_policy``).
"""
