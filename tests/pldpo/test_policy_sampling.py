"""pldpo.policy.generate_texts with sampling: seeded, prompt-major, greedy in the limit, both decoders."""

from __future__ import annotations

import pytest

from pldpo.policy import generate_texts
from pldpo.training.config import ModelConfig
from pldpo.training.model import load_base_model, load_tokenizer

PROMPTS = ["[EGO] speed 20 km/h. Go straight, the road ahead is clear.", "[EGO] speed 5 km/h. a red light"]


@pytest.fixture(scope="module")
def policy(tiny_model_dir):
    model = load_base_model(ModelConfig(name_or_path=str(tiny_model_dir), dtype="float32"))
    return model.eval(), load_tokenizer(str(tiny_model_dir))


@pytest.mark.parametrize("decoder", ["fast", "hf"])
def test_samples_are_seeded_and_prompt_major(policy, decoder):
    model, tok = policy
    run = lambda seed: generate_texts(model, tok, PROMPTS, max_new_tokens=12, temperature=1.5, num_samples=3,  # noqa: E731
                                      seed=seed, decoder=decoder)
    first = run(0)
    assert len(first) == 6 and run(0) == first
    assert len(set(first)) > 1 and run(1) != first  # a random model spreads its draws; another seed, other draws


def test_a_cold_temperature_samples_the_greedy_text(policy):
    model, tok = policy
    greedy = generate_texts(model, tok, PROMPTS, max_new_tokens=12)
    cold = generate_texts(model, tok, PROMPTS, max_new_tokens=12, temperature=1e-4, num_samples=2, seed=3)
    assert cold == [greedy[0], greedy[0], greedy[1], greedy[1]]
    nucleus = generate_texts(model, tok, PROMPTS, max_new_tokens=12, temperature=5.0, top_p=1e-6, num_samples=2,
                             seed=4)  # a nucleus of one token: the most likely one
    assert nucleus == cold


def test_bad_sampling_settings_are_refused(policy):
    model, tok = policy
    with pytest.raises(ValueError, match="needs temperature > 0"):
        generate_texts(model, tok, PROMPTS, num_samples=2)
    with pytest.raises(ValueError, match="top_p in"):
        generate_texts(model, tok, PROMPTS, temperature=1.0, top_p=0.0)
