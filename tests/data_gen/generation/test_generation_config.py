"""Generation config: shipped YAML files validate, problems are reported with their field."""

from pathlib import Path

import pytest

from data_gen.generation.generation_config import (
    PAPER_BETA,
    PAPER_REJECTED_K,
    PAPER_SCENE_MIX,
    GenerateConfig,
)
from pldpo_core.config import ConfigError, load_config, save_config

CONFIGS = Path(__file__).resolve().parents[3] / "configs" / "data"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_validate(path):
    load_config(GenerateConfig, path)


def test_paper_defaults():
    cfg = load_config(GenerateConfig, CONFIGS / "town01.yaml")
    assert (cfg.num_samples, cfg.num_routes, cfg.town) == (51124, 67, "town01")
    assert cfg.scene_mix == PAPER_SCENE_MIX and cfg.rejected_k == PAPER_REJECTED_K and cfg.beta_by_scene == PAPER_BETA
    assert cfg == GenerateConfig()  # the YAML mirrors the dataclass defaults


def test_every_problem_reported_at_once():
    with pytest.raises(ConfigError) as err:
        load_config(GenerateConfig, None, ["town=atlantis", "rejected_k.turn=50", "beta_by_scene.normal=0",
                                           "scene_mix.tunnel=0.1", "sim.horizon_s=0.1"])
    text = str(err.value)
    for part in ("town 'atlantis' is not a known town family", "rejected_k.turn must be in [1,",
                 "beta_by_scene.normal must be > 0", "scene_mix has unknown scene types ['tunnel']",
                 "sim.horizon_s must be in [1, 20] s"):
        assert part in text


def test_round_trip(tmp_path):
    cfg = load_config(GenerateConfig, None, ["candidates.draws_per_round=9", "risk.red_light=4"])
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(GenerateConfig, tmp_path / "c.yaml") == cfg
