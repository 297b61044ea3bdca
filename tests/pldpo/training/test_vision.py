"""Visual prefix (#17): the BEV raster, packed = naive with a prefix, the frozen reference encoder, save -> load,
precomputed features."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from data_gen.bev import CHANNELS, render_bev, world_to_pixel
from pldpo.policy import load_policy
from pldpo.training.config import LoraConfig, ModelConfig, load_train_config
from pldpo.training.data import Sample
from pldpo.training.loss import pl_dpo_loss
from pldpo.training.model import apply_lora, load_base_model, reference_mode
from pldpo.training.packing import forward_logps, forward_naive, forward_packed, pack_samples, pad_samples
from pldpo.training.vision import FEATURES_COLUMN, BevEncoder, load_encoder, prefix_embeds

from ..logp_close import assert_logps_close
from .test_packing import random_samples
from .test_trainer import TINY_CONFIG, overrides


def scene(i: int = 0, actors=None, command="left") -> dict:
    """A valid DESIGN §6 scene: a red light 18 m ahead, a junction at 20 m, one vehicle and one pedestrian."""
    if actors is None:
        actors = [{"id": 1, "kind": "vehicle", "x": 12.0 + i % 7, "y": 0.0, "vx": 5.0, "vy": 0.0},
                  {"id": 2, "kind": "pedestrian", "x": 8.0, "y": -3.0 + i % 3, "vx": 0.0, "vy": 1.2}]
    return {"schema": 1, "ego": {"speed": 6.0, "yaw_rate": 0.0, "speed_limit": 8.3}, "command": command,
            "road": {"junction_ahead_m": 20.0, "in_junction": False, "lanes_left_open": False,
                     "lanes_right_open": True, "curvature": 0.0},
            "signal": {"state": "red", "elapsed_s": 2.0, "distance_m": 18.0, "stop_sign": False},
            "weather": {"precipitation": 0, "fog_density": 0, "wetness": 0, "sun_altitude_deg": 45},
            "actors": actors}


def test_raster_is_deterministic_and_puts_actors_at_their_pixel():
    """A vehicle 30 m ahead, 4 m left -> row floor((52 - 30) / 1) = 22, column floor((16 - 4) / 0.5) = 24;
    a pedestrian at (10, -3) -> row 42, column 38; the red stop line at 18 m -> row 34, value 255."""
    s = scene(actors=[{"id": 1, "kind": "vehicle", "x": 30.0, "y": 4.0, "vx": 0.0, "vy": 0.0},
                      {"id": 2, "kind": "pedestrian", "x": 10.0, "y": -3.0, "vx": 0.0, "vy": 0.0},
                      {"id": 3, "kind": "static", "x": 60.0, "y": 0.0, "vx": 0.0, "vy": 0.0}])  # off the grid
    r = render_bev(json.dumps(s))
    assert r.shape == (len(CHANNELS), 64, 64) and r.dtype == np.uint8
    assert r.tobytes() == render_bev(s).tobytes()
    assert world_to_pixel(30.0, 4.0) == (22, 24) and world_to_pixel(10.0, -3.0) == (42, 38)
    assert r[3, 22, 24] == 255 and r[3, 22, 40] == 0  # vehicle channel, not on the other side
    assert r[4, 42, 38] == 255 and r[4].sum() // 255 <= 4  # a pedestrian covers a pixel or two
    assert r[5].sum() == 0  # the static actor is beyond the grid
    assert r[6, 34, 32] == 255 and r[6, 20].sum() == 0  # red stop line at x = 18 m, on the ego lane
    assert r[0, 51, 32] == 255 and r[0, 51, 0] == 0  # drivable under the ego, not 16 m to the left
    # the route turns left after the junction at 20 m (radius 10 m: it leaves at x = 30 m, row 22), right (6 m)
    assert r[2, 18:30, :28].sum() > 0 and r[2, 18:30, 36:].sum() == 0
    right = render_bev(scene(command="right"))
    assert right[2, 18:30, :28].sum() == 0 and right[2, 18:30, 36:].sum() > 0


def _lora_model(model_dir, gc=False):
    torch.manual_seed(0)
    base = load_base_model(ModelConfig(name_or_path=str(model_dir), dtype="float32"), gradient_checkpointing=gc)
    model = apply_lora(base, LoraConfig(r=4, alpha=8, dropout=0.0), gradient_checkpointing=gc)
    for name, p in model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.05)
    return model


def _visual_samples(n: int, vocab: int) -> list[Sample]:
    samples = random_samples(n, vocab, seed=3)
    for i, s in enumerate(samples):
        s.visual = render_bev(scene(i))
    return samples


def test_packed_equals_naive_with_a_visual_prefix(tiny_model_dir):
    """Log-probs and gradients (LoRA and encoder) of the PL-DPO loss agree between the two layouts (packed with
    activation checkpointing); the prefix is encoded once per sample (B rows) in both."""
    samples = _visual_samples(5, 300)
    samples[0].visual = json.dumps(scene(0))  # a scene is rendered batch by batch, like a raster given directly

    def run(packed: bool):
        model = _lora_model(tiny_model_dir, gc=packed).train()
        torch.manual_seed(1)
        encoder = BevEncoder(model.config.hidden_size, tokens=4)
        prefix = prefix_embeds(encoder, samples, "cpu")  # (B, L, H)
        assert prefix.shape == (5, 4, model.config.hidden_size)
        batch = pack_samples(samples, 0, prefix_len=4) if packed else pad_samples(samples, 0, prefix_len=4)
        out = forward_logps(model, batch, prefix_embeds=prefix)
        with torch.no_grad(), reference_mode(model):
            ref = forward_logps(model, batch, prefix_embeds=prefix.detach()).logps
        loss = pl_dpo_loss(out.logps, ref, batch.beta, mask=batch.mask,
                           chosen_nll=-out.logps[:, 0] / out.token_counts[:, 0], nll_weight=0.1).loss.mean()
        loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad}
        grads.update({f"vision.{n}": p.grad.clone() for n, p in encoder.named_parameters()})
        return out, grads

    (a, ga), (b, gb) = run(True), run(False)
    assert_logps_close(a.token_logps, b.token_logps, per_token=True)
    assert_logps_close(a.logps, b.logps)
    assert any(n.startswith("vision.") for n in ga) and set(ga) == set(gb)
    scale = max(g.abs().max() for g in gb.values())
    for name in gb:
        torch.testing.assert_close(ga[name], gb[name], rtol=1e-4, atol=1e-5 * float(scale), msg=name)
    with pytest.raises(ValueError, match="prefix slots"):
        forward_naive(_lora_model(tiny_model_dir), pad_samples(samples, 0, prefix_len=4))


@pytest.fixture(scope="module")
def bev_dataset(tmp_path_factory, pref_rows):
    import datasets

    rows = [{**r, "scene": json.dumps(scene(i))} for i, r in enumerate(pref_rows)]
    out = tmp_path_factory.mktemp("bev") / "data"
    datasets.Dataset.from_list(rows).save_to_disk(str(out))
    return out


def _batch_logps(model, encoder, trainer_samples, pad_id):
    batch = pack_samples(trainer_samples, pad_id, prefix_len=4)
    with torch.no_grad():
        return forward_packed(model, batch, prefix_embeds=prefix_embeds(encoder, trainer_samples, "cpu")).logps


def test_sft_then_pldpo_save_load_and_frozen_reference_encoder(tiny_model_dir, bev_dataset, tmp_path):
    """SFT with a BEV prefix saves the encoder beside adapter/ and merged/; loading either gives the trained
    log-probs; PL-DPO from merged/ trains the encoder while its reference keeps the SFT encoder state."""
    from pldpo.training.trainer import Trainer

    vision = ["model.vision=bev", "model.vision_tokens=4"]
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, bev_dataset, tmp_path / "sft", "stage=sft",
                                                   "train.max_steps=3", *vision))
    trainer = Trainer(cfg)
    try:
        start = {k: v.clone() for k, v in trainer.encoder.state_dict().items()}
        trainer.train()
        trainer.model.eval()
        samples = trainer.eval_samples[:4]
        trained = _batch_logps(trainer.model, trainer.encoder, samples, trainer.pad_id)
        assert any(not torch.equal(start[k], v) for k, v in trainer.encoder.state_dict().items())  # it trained
    finally:
        trainer.close()
    sft = tmp_path / "sft"
    for where in ("adapter", "merged"):
        assert (sft / where / "vision.safetensors").exists() and (sft / where / "vision.json").exists()
    model, _ = load_policy(str(tiny_model_dir), str(sft / "adapter"), allow_vision=True)
    with pytest.raises(ValueError, match="visual encoder"):
        load_policy(str(tiny_model_dir), str(sft / "adapter"))
    assert_logps_close(_batch_logps(model, load_encoder(sft / "adapter"), samples, trainer.pad_id), trained)
    merged, _ = load_policy(str(sft / "merged"), allow_vision=True)
    sft_encoder = load_encoder(sft / "merged")
    assert_logps_close(_batch_logps(merged, sft_encoder, samples, trainer.pad_id), trained)

    cfg = load_train_config(TINY_CONFIG, overrides(sft / "merged", bev_dataset, tmp_path / "pl", "train.max_steps=3",
                                                   "train.lr=5e-3", *vision))
    trainer = Trainer(cfg)
    try:
        trainer.train()
        for k, v in sft_encoder.state_dict().items():  # reference = the SFT state, frozen
            assert torch.equal(trainer.ref_encoder.state_dict()[k], v), k
        assert not all(torch.equal(trainer.encoder.state_dict()[k], v) for k, v in sft_encoder.state_dict().items())
        assert not any(p.requires_grad for p in trainer.ref_encoder.parameters())
        batch = pack_samples(samples, trainer.pad_id, prefix_len=4)
        ref = trainer._reference_logps(samples, batch)
    finally:
        trainer.close()
    assert_logps_close(ref, _batch_logps(merged, sft_encoder, samples, trainer.pad_id))


def test_a_row_with_precomputed_features_trains(tiny_model_dir, pref_rows, tmp_path):
    """visual_features: L = 3 tokens × F = 24 float16 numbers per row, through the trainable projector."""
    import datasets

    from pldpo.training.trainer import train

    rng = np.random.default_rng(0)
    rows = [{**r, FEATURES_COLUMN: rng.standard_normal((3, 24)).astype(np.float16).tolist()} for r in pref_rows]
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "data"))
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, tmp_path / "data", tmp_path / "out",
                                                   "train.max_steps=2", "model.vision=features",
                                                   "model.vision_feature_dim=24"))
    summary = train(cfg)
    assert summary["status"] == "completed" and np.isfinite(summary["final_train"]["train/loss"])
    spec = json.loads((tmp_path / "out" / "adapter" / "vision.json").read_text())
    assert spec["kind"] == "features" and spec["feature_dim"] == 24 and spec["projector"] is True
    rows[5] = {**rows[5], FEATURES_COLUMN: [[1.0, 2.0]]}  # 1 × 2: another L than the rest
    datasets.Dataset.from_list(rows).save_to_disk(str(tmp_path / "bad"))
    cfg = load_train_config(TINY_CONFIG, overrides(tiny_model_dir, tmp_path / "bad", tmp_path / "out2",
                                                   "model.vision=features", "model.vision_feature_dim=24"))
    with pytest.raises(ValueError, match="same L"):
        train(cfg)


def test_generation_with_a_prefix_equals_the_tokens_it_replaces(tiny_model_dir, tiny_tokenizer):
    """Greedy generation with prefix embeddings = the embeddings of 3 tokens q gives the text that the ids
    q + prompt give without a prefix (a left-padded batch of prompts of different lengths)."""
    from pldpo.policy import generate_texts
    from pldpo.training.data import tokenize_prompt

    tok = tiny_tokenizer
    model = _lora_model(tiny_model_dir).eval()
    prompts = ["Turn left, the road ahead is clear for 30 m.",
               "[EGO] speed 25 km/h, limit 30 km/h. Go straight, BUT a red light is 12 m ahead, so slow down."]
    q = torch.tensor([[40, 41, 42], [50, 60, 70]])  # (2, 3) the prefix's tokens
    expected = []
    for k, p in enumerate(prompts):
        ids = q[k].tolist() + tokenize_prompt(tok, p, use_chat_template=False, protect_from=None)[0]
        gen = model.generate(input_ids=torch.tensor([ids]), do_sample=False, max_new_tokens=8,
                             pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id)
        expected.append(tok.decode(gen[0, len(ids):], skip_special_tokens=True).strip())
    with torch.no_grad():
        prefix = model.get_input_embeddings()(q)  # (2, 3, H)
    assert generate_texts(model, tok, prompts, max_new_tokens=8, prefix_embeds=prefix) == expected

    from pldpo.policy import VisionLMGenerator
    from pldpo.training.vision import scene_prefix

    torch.manual_seed(2)
    encoder = BevEncoder(model.config.hidden_size, tokens=4)
    scenes = [scene(0), scene(1, command="right")]
    gen = VisionLMGenerator(model, tok, encoder, max_new_tokens=8)
    assert gen(prompts, scenes=scenes) == generate_texts(model, tok, prompts, max_new_tokens=8,
                                                         prefix_embeds=scene_prefix(encoder, scenes))
    with pytest.raises(ValueError, match="one scene per prompt"):
        gen(prompts)


def test_closed_loop_drives_a_vision_policy_under_vision_only(tiny_model_dir, bev_dataset, tmp_path):
    """`evaluate closed-loop` loads a vision policy with its encoder (VisionLMGenerator: BEV prefix of every
    observed scene); vision_only prompts carry no scene text; a text generator is refused vision_only."""
    import dataclasses

    from pldpo.commands.evaluate import _generator
    from pldpo.evaluation.agents import LMGenerator, PolicyAgent
    from pldpo.evaluation.closed_loop import load_suite, run_suite
    from pldpo.policy import VisionLMGenerator, load_vision_policy
    from pldpo.training.trainer import train
    from pldpo.training.vision import VISION_ONLY_PROMPT

    sft = tmp_path / "sft"
    train(load_train_config(TINY_CONFIG, overrides(tiny_model_dir, bev_dataset, sft, "stage=sft", "train.max_steps=2",
                                                   "model.vision=bev", "model.vision_tokens=4")))
    model, tok, encoder, _ = load_vision_policy(tiny_model_dir, sft / "adapter")
    gen = _generator(model, tok, encoder, True, 24)
    assert isinstance(gen, VisionLMGenerator)
    assert isinstance(_generator(model, tok, None, True, 24), LMGenerator)
    with pytest.raises(ValueError, match="vision_only"):
        PolicyAgent(LMGenerator(model, tok), "vision_only")
    suite = load_suite(Path(__file__).resolve().parents[3] / "configs" / "eval" / "paper16.yaml")
    suite = dataclasses.replace(suite, routes=[dataclasses.replace(suite.routes[0], length_m=20.0)])
    seen = []

    class Recording:
        wants_scenes = True

        def __call__(self, prompts, *, scenes):
            seen.append((list(prompts), list(scenes)))
            return gen(prompts, scenes=scenes)

    results = run_suite(suite, PolicyAgent(Recording(), "vision_only"), repetitions=1)
    assert len(results) == 1 and seen
    assert all(p == VISION_ONLY_PROMPT for prompts, _ in seen for p in prompts)
    assert all(len(prompts) == len(scenes) for prompts, scenes in seen)
