"""Risk components -> severity and level, with hand-computed numbers."""

import numpy as np

from data_gen.generation.generation_config import RiskWeights
from data_gen.generation.risk import components, level, severity
from data_gen.generation.rollout import RolloutMeasures


def _measures(**kw):
    base = dict(collision=np.zeros((1, 1, 4), bool), collision_speed=np.zeros((1, 1)), red_light=np.zeros((1, 1), bool),
                min_ttc=np.full((1, 1), 10.0), off_road=np.zeros((1, 1)), route_deviation=np.zeros((1, 1)),
                progress=np.full((1, 1), 20.0), max_accel=np.full((1, 1), 1.0), max_lat_accel=np.zeros((1, 1)),
                first_controls=np.zeros((1, 1, 3)), final_speed=np.zeros((1, 1)))
    base.update(kw)
    return RolloutMeasures(**base)


def test_severity_hand_computed():
    """Pedestrian hit at 6 m/s, min TTC 1.5 s, 0.5 m off road, 5 m less progress than the
    expert's 25 m, max accel 5 m/s²:
        10·1 + 0.3·6 + 3·(3 − 1.5)/3 + 1.5·0.5 + 0.08·5 + 0.2·(5 − 3)
      = 10 + 1.8 + 1.5 + 0.75 + 0.4 + 0.4 = 14.85"""
    m = _measures(collision=np.array([[[False, True, False, False]]]), collision_speed=np.full((1, 1), 6.0),
                  min_ttc=np.full((1, 1), 1.5), off_road=np.full((1, 1), 0.5), progress=np.full((1, 1), 20.0),
                  max_accel=np.full((1, 1), 5.0))
    comp = components(m, np.full((1, 1), 25.0), comfort_accel=3.0)
    assert np.isclose(severity(comp, RiskWeights())[0, 0], 14.85)
    assert level(comp)[0, 0] == 0  # critical


def test_clean_rollout_has_zero_severity_and_levels():
    comp = components(_measures(), np.full((1, 1), 20.0), comfort_accel=3.0)
    assert severity(comp, RiskWeights())[0, 0] == 0.0
    assert level(comp)[0, 0] == 2  # medium
    comp = components(_measures(min_ttc=np.full((1, 1), 1.0)), np.full((1, 1), 20.0), comfort_accel=3.0)
    assert level(comp)[0, 0] == 1  # high
    assert np.isclose(severity(comp, RiskWeights())[0, 0], 3.0 * 2.0 / 3.0)
    comp = components(_measures(red_light=np.ones((1, 1), bool)), np.full((1, 1), 20.0), comfort_accel=3.0)
    assert severity(comp, RiskWeights(red_light=2.5))[0, 0] == 2.5
