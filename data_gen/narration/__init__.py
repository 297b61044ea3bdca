"""Scene narration (DESIGN §7): template / flat / Causal Scene Narration text, perception noise,
and the dataset re-render hook.

    from data_gen.narration import render, NoiseConfig
    render(scene, "csn").text
    render(scene, "flat", noise=NoiseConfig(distance_sigma_m=1.0, miss_rate=0.1, seed=3), seed=0)

Modules: ``facts`` (what is stated: relevance filter, conflict types, urgency), ``csn``,
``flat``, ``template`` (the three renderers), ``noise``, ``core`` (``render``), ``dataset``.
"""

from data_gen.narration.core import CONDITIONS, Narration, render
from data_gen.narration.dataset import rerender_dataset, rerender_prompts, save_dataset_atomic
from data_gen.narration.facts import Facts, extract_facts
from data_gen.narration.noise import NoiseConfig, apply_noise

__all__ = [
    "CONDITIONS",
    "Narration",
    "render",
    "NoiseConfig",
    "apply_noise",
    "Facts",
    "extract_facts",
    "rerender_dataset",
    "rerender_prompts",
    "save_dataset_atomic",
]
