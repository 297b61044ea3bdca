"""Preference data generation: scenes -> perturbed candidates -> rollouts -> risk -> ranked rows.

``perturbations`` (named families of rejected candidates), ``rollout`` (candidates driven in the
simulator), ``risk`` (named risk components, severity, level), ``batches`` (one batch of scenes ->
ranked Plackett-Luce samples), ``generate`` (a whole run: parallel, resumable, sharded),
``generation_config`` (``pldpo generate``'s config), ``action_risk`` (any action scored at a row's
branch point), ``label_checks``, ``report`` and ``row_view`` (the dataset card, from the rows alone).
"""
