"""Dataset card (data_gen.generation.report), row picture (data_gen.generation.row_view) and the ``pldpo data-report`` command."""

from __future__ import annotations

import argparse
import json

import pytest

from data_gen.generation.report import (
    card_markdown,
    dataset_card,
    main_component,
    risk_contributions,
    write_report,
)
from data_gen.generation.row_view import ROLLOUT_FIELD, candidate_paths, draw_row, find_row
from pldpo.commands import data_report


def _scene():
    return {"schema": 1, "ego": {"speed": 7.0, "yaw_rate": 0.0, "speed_limit": 8.33}, "command": "follow",
            "road": {"junction_ahead_m": 30.0, "in_junction": False, "lanes_left_open": True,
                     "lanes_right_open": False, "curvature": 0.01},
            "signal": {"state": "red", "elapsed_s": 2.0, "distance_m": 30.0, "stop_sign": False},
            "weather": {"precipitation": 0.0, "fog_density": 0.0, "wetness": 0.0, "sun_altitude_deg": 45.0},
            "actors": [{"id": 1, "kind": "pedestrian", "x": 12.0, "y": -3.0, "vx": 0.0, "vy": 1.4},
                       {"id": 2, "kind": "vehicle", "x": -9.0, "y": 0.0, "vx": 7.0, "vy": 0.0}]}


def _row(i, scene_type, rejected_risk, families, comps):
    k = len(rejected_risk)
    return {"id": f"town01-r000-{i:06d}", "scene_type": scene_type, "scene": json.dumps(_scene()),
            "prompt": "[EGO] speed 25 km/h, limit 30 km/h. Follow the lane BUT the red light at 30 m requires a stop.",
            "prompt_condition": "csn", "action_format": "waypoints",
            "chosen": "waypoints: (3.0,0.0) (5.5,0.1) (7.5,0.3) (9.0,0.4) (10.0,0.5) speed: 1.0",
            "rejected": ["waypoints: (3.5,0.0) (7.0,0.2) (10.5,0.5) (14.0,1.0) (17.5,1.5) speed: 7.0"] * k,
            "chosen_action": [3.0, 0.0, 5.5, 0.1, 7.5, 0.3, 9.0, 0.4, 10.0, 0.5, 1.0],
            "rejected_actions": [[3.5, 0.0, 7.0, 0.2, 10.5, 0.5, 14.0, 1.0, 17.5, 1.5, 7.0]] * k,
            "chosen_risk": 0.1, "rejected_risk": rejected_risk, "rejected_family": families,
            "risk_components": json.dumps(comps)}


ROWS = [
    _row(0, "red_light", [1.0, 5.2], ["over_timid_stop", "ignore_hazard"],
         [{"min_ttc": 10.0}, {"progress": 10.0}, {"red_light": 1.0, "min_ttc": 1.5}]),
    _row(1, "normal", [0.5, 0.9, 2.0], ["lane_departure", "over_speed", "wrong_direction"],
         [{"min_ttc": 10.0}, {"route_deviation": 0.5}, {"comfort": 4.5}, {"route_deviation": 2.0}]),
]


def test_risk_contributions_hand_computed():
    """Defaults: min TTC 1.5 s with τ = 3 s -> 3 · (3 − 1.5) / 3 = 1.5; comfort 2 m/s² -> 0.2 · 2 = 0.4."""
    w = {"min_ttc": 3.0, "ttc_threshold": 3.0, "comfort": 0.2}
    assert risk_contributions({"min_ttc": 1.5, "comfort": 2.0}, w) == {"min_ttc": 1.5, "comfort": 0.4}
    assert main_component({"min_ttc": 1.5, "comfort": 2.0}, w) == "min_ttc"
    assert main_component({"min_ttc": 10.0}, w) == "none"


def test_card_tables_hand_computed():
    """Row 0: gap 1.0 − 0.1 = 0.9; row 1: 0.5 − 0.1 = 0.4. Rejected contributions (default weights):
    progress 0.08 · 10 = 0.8, red light 5 + min TTC 1.5 = 6.5, route deviation 0.5 + 2 = 2.5, comfort 0.9;
    total 10.7 -> red_light 5 / 10.7 = 46.7 %."""
    card = dataset_card(ROWS, {"scene_mix": {"normal": 0.5, "red_light": 0.25, "turn": 0.25}})
    assert card["scene_types"]["normal"] == {"count": 1, "share": 0.5, "requested": 0.5}
    assert card["scene_types"]["turn"]["count"] == 0
    assert card["k_distribution"] == {2: 1, 3: 1}
    assert card["risk_gap"]["values"] == pytest.approx([0.9, 0.4])
    assert card["risk_by_rank"]["rejected #1"]["mean"] == pytest.approx(0.75)
    assert card["risk_by_rank"]["rejected #3"]["n"] == 1
    assert card["families"]["red_light"]["ignore_hazard"] == 1
    assert card["component_share"]["red_light"] == pytest.approx(5 / 10.7)
    assert card["main_component_by_rank"][2] == {"red_light": 1, "comfort": 1}
    md = card_markdown(card, "demo")
    assert "| red_light | 1 | 0.500 | 0.250 |" in md and "`stops_explained`" in md
    assert "![risk_gap](report/risk_gap.png)" in md


def test_write_report_and_show(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "data.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS))
    out, card = write_report(data)
    assert out == data / "report.md" and out.read_text().startswith("# Dataset card: data")
    for name in ("scene_types", "k_distribution", "risk_by_rank", "risk_gap", "families", "components"):
        assert (data / "report" / f"{name}.png").stat().st_size > 1000
    saved = json.loads((data / "report.json").read_text())
    assert saved["checks"]["red_light_runs"]["total"] == 1
    args = argparse.Namespace(data=str(data), out=str(tmp_path / "row.png"), show=ROWS[0]["id"], no_figures=False)
    assert data_report.run(args) == 0 and (tmp_path / "row.png").stat().st_size > 5000
    with pytest.raises(ValueError, match="no row with id 'nope'"):
        find_row(ROWS, "nope")


def test_candidate_paths_waypoints_or_rollout_hook(tmp_path):
    paths, rollouts = candidate_paths(ROWS[0])
    assert not rollouts and len(paths) == 3 and paths[0][0] == (0.0, 0.0) and paths[0][-1] == (10.0, 0.5)
    with_roll = dict(ROWS[0], **{ROLLOUT_FIELD: json.dumps([[[0, 0], [1, 0]], [[0, 0], [2, 1]], [[0, 0], [3, 1]]])})
    paths, rollouts = candidate_paths(with_roll)
    assert rollouts and paths[2] == [(0.0, 0.0), (3.0, 1.0)]
    assert draw_row(with_roll, tmp_path / "r.png").stat().st_size > 5000


def test_data_report_is_a_pldpo_subcommand():
    from pldpo.cli import SUBCOMMANDS

    assert SUBCOMMANDS["data-report"][0] == "pldpo.commands.data_report"
