"""LMDrive dataset layout -> scenes and preference samples, on a small fixture written here.

Fixture (10 Hz frames, LMDrive's gps frame gps_x = −y_carla, gps_y = x_carla, compass
θ = radians(yaw) + π/2):

* route A ``routes_town01_short_w3_...``: 100 frames straight east along CARLA y = 1.75 at
  5 m/s (0.5 m per frame) from x = 10, θ = π/2; junction frames 80..99 (x >= 50);
  actors_data every frame: light 77 (stop line at x = 48) red for frames < 30, green after;
  a pedestrian 25 m ahead on the right walking left in frames 40..49 (pedestrian flag set);
  a car 20 m ahead in the lane at 5 m/s. Instruction and notice index files.
* route B ``routes_town02_turn_w1_...``: 60 frames on a left-turn circle of radius 10 m at
  4 m/s, no actors_data; frame 30 raises a vehicle hazard flag.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from data_gen.carla_bridge import lmdrive_import as li
from data_gen.generation.generation_config import PAPER_BETA, PAPER_REJECTED_K
from data_gen.schema.scene import validate_scene

ROUTE_A = "data/routes_town01_short_w3_12_12_05_00_00"
ROUTE_B = "data/routes_town02_turn_w1_12_12_05_00_01"


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _frame(x, y, yaw_deg, speed, command=4, **extra):
    gx, gy = -y, x
    m = {"gps_x": gx, "gps_y": gy, "x": x, "y": y, "theta": math.radians(yaw_deg) + math.pi / 2, "speed": speed,
         "command": command, "is_junction": False, "should_brake": 0, "should_slow": 0,
         "is_vehicle_present": [], "is_bike_present": [], "is_lane_vehicle_present": [],
         "is_junction_vehicle_present": [], "is_pedestrian_present": [], "is_red_light_present": [],
         "is_stop_sign_present": [], "affected_light_id": -1, "target_speed": speed, "steer": 0.0,
         "throttle": 0.5, "brake": 0.0,
         "weather": {"precipitation": 10.0, "fog_density": 5.0, "wetness": 20.0, "sun_altitude_angle": 60.0}}
    m.update(extra)
    return m


def write_fixture(root: Path) -> Path:
    a = root / ROUTE_A
    for t in range(100):
        x = 10.0 + 0.5 * t
        extra = {"is_junction": x >= 50.0, "affected_light_id": 77, "command": 4 if t < 40 else 3}
        if 40 <= t < 50:
            extra["is_pedestrian_present"] = [33]
            extra["should_brake"] = 1
        _write(a / "measurements" / f"{t:04d}.json", _frame(x, 1.75, 0.0, 5.0, **extra))
        actors = {
            "1": {"loc": [x, 1.75, 0.0], "ori": [1, 0, 0], "box": [2.4, 1.0, 0.8], "vel": [5.0, 0, 0], "tpe": 0},
            "5": {"loc": [x + 20.0, 1.75, 0.0], "ori": [1, 0, 0], "box": [2.3, 0.9, 0.8], "vel": [5.0, 0, 0],
                  "tpe": 0},
            "77": {"loc": [52.0, 6.0, 0.0], "ori": [1.0, 0.0, 0.0], "sta": 0 if t < 30 else 2, "tpe": 2,
                   "taigger_loc": [-4.0, -4.25, 0.0], "trigger_ori": [1, 0, 0], "trigger_box": [1.5, 1.5]},
        }
        if 40 <= t < 50:
            actors["33"] = {"loc": [x + 25.0, 5.75, 0.0], "ori": [0, -1, 0], "box": [0.3, 0.3, 0.9],
                            "vel": [0.0, -1.2, 0.0], "tpe": 1}
        _write(a / "actors_data" / f"{t:04d}.json", actors)
    b = root / ROUTE_B
    radius, speed = 10.0, 4.0
    for t in range(60):
        phi = speed * 0.1 * t / radius  # turned angle [rad], counter-clockwise seen from above
        # left turn in CARLA (y to the south): centre 10 m to the ego's left = CARLA −y
        x, y = radius * math.sin(phi), -(radius - radius * math.cos(phi))
        extra = {"command": 1, "is_junction": True}
        if t == 30:
            extra.update(is_vehicle_present=[9], should_brake=1)
        _write(b / "measurements" / f"{t:04d}.json", _frame(x, y, -math.degrees(phi), speed, **extra))
    (root / "dataset_index.txt").write_text(f"{ROUTE_A} 100\n{ROUTE_B} 60\n")
    nav = {"route_path": ROUTE_A, "town_id": 1, "weather_id": 3, "start_frame": 0, "end_frame": 60,
           "instruction": "Follow-02-s1", "instruction_id": 40, "instruction_args": [], "route_frames": 100}
    (root / "navigation_instruction_list.txt").write_text(json.dumps(nav) + "\n")
    _write(root / "notice_instruction_list.json",
           {ROUTE_A: [{"frame_id": 38, "instruction": "Notice-01", "instruction_id": 56}]})
    return root


@pytest.fixture()
def lmdrive_root(tmp_path):
    return write_fixture(tmp_path / "lmdrive")


def _log(root, rel):
    inst, notices = li._read_indexes(root)
    return li.read_route(root / rel, root, inst, notices)


def test_straight_frame_scene_and_chosen_action(lmdrive_root):
    """Frame 10: ego at x = 15. Junction at frame 80 -> 70 frames x 0.5 m = 35 m ahead.

    Light 77: stop line at (52 − 4, 6 − 4.25) = (48, 1.75) -> 33 m ahead, red since the route
    start: elapsed >= 10 frames x 0.1 s = 1.0 s. Car 5 at x + 20 -> (20, 0) at 5 m/s; the ego's
    own entry (id 1) is dropped. Chosen: positions at frames 15, 20, ..., 35 -> x = 2.5 k.
    """
    log = _log(lmdrive_root, ROUTE_A)
    assert (log.town, log.weather_id, len(log.frames)) == ("town01", 3, 100)
    scene = li.frame_scene(log, 10)
    validate_scene(scene)
    assert scene["command"] == "follow"
    assert scene["ego"] == {"speed": 5.0, "yaw_rate": 0.0, "speed_limit": round(30 / 3.6, 3)}
    assert scene["road"] == {"junction_ahead_m": 35.0, "in_junction": False, "lanes_left_open": False,
                             "lanes_right_open": False, "curvature": 0.0}
    assert scene["signal"] == {"state": "red", "elapsed_s": 1.0, "distance_m": 33.0, "stop_sign": False}
    assert scene["weather"] == {"precipitation": 10.0, "fog_density": 5.0, "wetness": 20.0, "sun_altitude_deg": 60.0}
    assert scene["actors"] == [{"id": 5, "kind": "vehicle", "x": 20.0, "y": 0.0, "vx": 5.0, "vy": 0.0}]
    assert scene["lmdrive"] == {"route": ROUTE_A, "frame": 10, "instruction": "Follow-02-s1", "instruction_id": 40}
    action = li.chosen_action(log, 10)
    assert action == pytest.approx([2.5, 0, 5.0, 0, 7.5, 0, 10.0, 0, 12.5, 0, 5.0], abs=1e-9)
    assert li.chosen_action(log, 80) is None  # frame 105 does not exist


def test_green_light_elapsed_pedestrian_and_notice(lmdrive_root):
    """Frame 40 (x = 30): green since frame 30 -> 1.0 s; pedestrian at (25, −4) walking left 1.2 m/s."""
    log = _log(lmdrive_root, ROUTE_A)
    scene = li.frame_scene(log, 40)
    assert scene["command"] == "straight"
    assert scene["signal"]["state"] == "green" and scene["signal"]["elapsed_s"] == 1.0
    assert scene["signal"]["distance_m"] == 18.0
    ped = [a for a in scene["actors"] if a["kind"] == "pedestrian"]
    assert ped == [{"id": 33, "kind": "pedestrian", "x": 25.0, "y": -4.0, "vx": 0.0, "vy": 1.2}]
    assert scene["lmdrive"]["notice"] == "Notice-01"
    assert li.classify_frame(log.frames[40], scene) == "pedestrian"
    assert li.classify_frame(log.frames[10], li.frame_scene(log, 10)) == "red_light"
    assert li.frame_scene(log, 85)["road"]["in_junction"] is True


def test_left_turn_signs(lmdrive_root):
    """Circle of radius 10 m at 4 m/s turning left: κ = +0.1 1/m, yaw rate = v/R = +0.4 rad/s.

    First waypoint after 0.5 s: arc 2 m, φ = 0.2 rad -> (R sin φ, R (1 − cos φ)) = (1.987, 0.199):
    the chosen waypoints bend to the LEFT (y > 0).
    """
    log = _log(lmdrive_root, ROUTE_B)
    scene = li.frame_scene(log, 0)
    assert scene["command"] == "left" and scene["road"]["in_junction"] is True
    assert scene["road"]["curvature"] == pytest.approx(0.1, rel=0.02)
    assert scene["ego"]["yaw_rate"] == pytest.approx(0.4, rel=1e-3)
    action = li.chosen_action(log, 0)
    assert action[0:2] == pytest.approx([10 * math.sin(0.2), 10 * (1 - math.cos(0.2))], abs=1e-6)
    assert all(action[2 * k + 1] > 0 for k in range(5))
    assert scene["actors"] == [] and scene["signal"]["state"] == "none"


def test_import_writes_a_schema_v1_dataset(lmdrive_root, tmp_path):
    datasets = pytest.importorskip("datasets")
    from data_gen.narration import render

    out = tmp_path / "out"
    summary = li.import_lmdrive(lmdrive_root, out, li.LMDriveImportConfig(frame_stride=10))
    assert summary["routes"] == 2 and summary["scenes"] == 10 + 6
    skipped = summary["skipped"]
    assert skipped["hazard flagged but no actor state logged"] == 1  # route B frame 30
    assert skipped["too few future frames for the chosen action"] == 2 + 2  # frames 80, 90 (A); 40, 50 (B)
    ds = datasets.load_from_disk(str(out))
    assert len(ds) == summary["samples"] > 0
    required = {"id", "schema_version", "town", "route", "seed", "scene_type", "beta", "scene", "prompt", "chosen",
                "rejected", "chosen_risk", "rejected_risk", "rejected_level", "rejected_family", "risk_components",
                "action_format", "chosen_action", "rejected_actions"}
    assert required <= set(ds.column_names)
    from data_gen.generation.perturbations import FAMILIES
    from data_gen.schema.actions import parse_action

    for row in ds:
        assert row["schema_version"] == 1 and row["action_format"] == "waypoints"
        scene = json.loads(row["scene"])
        validate_scene(scene)
        assert row["prompt"] == render(scene, "csn").text
        k = len(row["rejected"])
        assert 1 <= k <= PAPER_REJECTED_K[row["scene_type"]]
        assert len(row["rejected_risk"]) == len(row["rejected_level"]) == len(row["rejected_family"]) == k
        assert all(r > row["chosen_risk"] + 0.05 for r in row["rejected_risk"])  # min_risk_margin
        assert row["rejected_risk"] == sorted(row["rejected_risk"])
        assert set(row["rejected_level"]) <= {"critical", "high", "medium"}
        assert set(row["rejected_family"]) <= set(FAMILIES)
        assert len(json.loads(row["risk_components"])) == k + 1
        assert parse_action(row["chosen"]).tolist() == pytest.approx(row["chosen_action"])
        assert row["beta"] == PAPER_BETA[row["scene_type"]]
    straight = ds.filter(lambda r: r["id"] == "town01-r000-000010")[0]
    assert straight["chosen"] == "waypoints: (2.5,0.0) (5.0,0.0) (7.5,0.0) (10.0,0.0) (12.5,0.0) speed: 5.0"
    assert (out / "summary.json").is_file() and (out / "config.yaml").is_file()
    assert len((out / "scenes.jsonl").read_text().splitlines()) == 16
    # the trainer's loader accepts every row
    pdata = pytest.importorskip("pldpo.training.data")
    from pldpo.training.config import PAPER_BETA_BY_SCENE

    for i, row in enumerate(pdata.load_rows(out)):
        pdata.check_row(row, i, PAPER_BETA_BY_SCENE, str(out))


def test_cli_main_and_errors(lmdrive_root, tmp_path, capsys):
    from pldpo.cli import main

    out = tmp_path / "scenes"
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--scenes-only", "--frame-stride", "20"]) == 0
    assert len((out / "scenes.jsonl").read_text().splitlines()) == 5 + 3
    bad = lmdrive_root / ROUTE_A / "measurements" / "0003.json"
    m = json.loads(bad.read_text())
    del m["speed"]
    bad.write_text(json.dumps(m))
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--scenes-only"]) == 2
    err = capsys.readouterr().err
    assert "0003.json: missing field 'speed'" in err
    assert main(["import-lmdrive", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "dataset root not found" in capsys.readouterr().err
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "frame_stride=0"]) == 2
    assert "frame_stride must be >= 1" in capsys.readouterr().err
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--set", "frame_stride=0"]) == 2  # the old spelling
    err = capsys.readouterr().err
    assert "--set is deprecated" in err and "frame_stride must be >= 1" in err


def test_a_missing_frame_or_a_nan_actor_is_refused_and_nothing_is_left_behind(lmdrive_root, tmp_path, capsys):
    """Issue #31: a gap in measurements/ would shift every later frame; a NaN location would drop the actor;
    a failed import leaves no partial scenes.jsonl (it is written only once every route has been read)."""
    from pldpo.cli import main

    out = tmp_path / "out"
    gap = lmdrive_root / ROUTE_B / "measurements" / "0007.json"
    saved = gap.read_text()
    gap.unlink()
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--scenes-only"]) == 2
    err = capsys.readouterr().err
    assert f"{gap.parent}: frame 0007.json is missing (the next one is 0008.json)" in err
    assert not (out / "scenes.jsonl").exists()  # route A was read before the error: nothing of it was written
    gap.write_text(saved)
    actors = lmdrive_root / ROUTE_A / "actors_data" / "0042.json"
    data = json.loads(actors.read_text())
    data["33"]["loc"][0] = float("nan")
    actors.write_text(json.dumps(data))
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--scenes-only"]) == 2
    assert f"{actors}: actor 33: field 'loc' must hold finite numbers, got [nan" in capsys.readouterr().err
    assert not (out / "scenes.jsonl").exists()


# --------------------------------------------------------------------------- #
# the policy's own samples (import_lmdrive(policy=...); the command builds it from --policy)
# --------------------------------------------------------------------------- #
FAST = "waypoints: (6.0,0.0) (12.0,0.0) (18.0,0.0) (24.0,0.0) (30.0,0.0) speed: 12.0"
LOGGED = "waypoints: (2.5,0.0) (5.0,0.0) (7.5,0.0) (10.0,0.0) (12.5,0.0) speed: 5.0"  # route A's straight frames


class Scripted:
    """A policy without a model: a fast action twice, one unparsable text and route A's logged action."""

    run_id = "scripted@0"

    def __init__(self, texts=(FAST, FAST, "no action", LOGGED)):
        self.texts, self.calls = list(texts), []

    def sample(self, prompts, num, seed):
        self.calls.append((list(prompts), num, seed))
        return [(self.texts * num)[:num] for _ in prompts]


def _rows(out):
    return [json.loads(line) for line in (out / "data.jsonl").read_text().splitlines()]


ON_POLICY = ("source", "chosen_rule", "chosen_family", "lowest_family", "expert_risk", "policy_risk",
             "route_lateral_m", "iteration", "policy_run")


def test_policy_samples_join_the_candidates_where_riskier(lmdrive_root, tmp_path):
    pytest.importorskip("datasets")
    from data_gen.generation.on_policy_report import on_policy_section
    from data_gen.narration import render

    base = tmp_path / "base"
    li.import_lmdrive(lmdrive_root, base, li.LMDriveImportConfig())
    policy, out = Scripted(), tmp_path / "policy"
    summary = li.import_lmdrive(lmdrive_root, out, li.LMDriveImportConfig(), policy=policy)
    items = sum(len(prompts) for prompts, _, _ in policy.calls)
    assert len(policy.calls) == 2 and {num for _, num, _ in policy.calls} == {4}  # one call per route
    assert summary["policy_run"] == "scripted@0" and summary["policy_samples"] == 4 * items
    assert summary["policy_unparsed"] == items  # "no action": counted, never a candidate
    rows, plain = _rows(out), _rows(base)
    asked = {prompt for prompts, _, _ in policy.calls for prompt in prompts}
    assert [r["id"] for r in rows] == [r["id"] for r in plain]
    assert summary["policy_rejected"] == sum(f == "policy" for r in rows for f in r["rejected_family"]) > 0
    assert summary["policy_equal_chosen"] == sum(r["chosen"] == LOGGED for r in rows) > 0
    for r, p in zip(rows, plain):
        assert r["prompt"] == render(json.loads(r["scene"]), "csn").text and r["prompt"] in asked  # the row's prompt
        assert r["chosen_rule"] == r["chosen_family"] == "expert" and r["policy_run"] == "scripted@0"
        assert r["expert_risk"] == r["chosen_risk"] and r["iteration"] == 1 and len(r["policy_risk"]) == 3
        assert r["source"] == ["expert"] + ["policy" if f == "policy" else "expert" for f in r["rejected_family"]]
        own = [t for t, f in zip(r["rejected"], r["rejected_family"]) if f == "policy"]
        assert r["chosen"] != LOGGED or LOGGED not in own  # a sample equal to the logged action: never rejected
        assert set(own) <= {FAST, LOGGED} and len(set(r["rejected"])) == len(r["rejected"])  # FAST twice: once
        assert all(r["rejected_risk"][r["rejected"].index(t)] > r["chosen_risk"] + 0.05 for t in own)
        assert r["rejected_risk"] == sorted(r["rejected_risk"])
        keep = [i for i, f in enumerate(r["rejected_family"]) if f != "policy"]  # the perturbations: as without
        assert [r["rejected"][i] for i in keep] == p["rejected"] and r["chosen_risk"] == p["chosen_risk"]
        assert [r["rejected_risk"][i] for i in keep] == p["rejected_risk"]
    sec = on_policy_section(rows)
    assert sec["policy_runs"] == ["scripted@0"] and sum(
        t["policy_rejected"] for t in sec["by_scene_type"].values()) == summary["policy_rejected"]
    pdata = pytest.importorskip("pldpo.training.data")
    from pldpo.training.config import PAPER_BETA_BY_SCENE

    for i, row in enumerate(pdata.load_rows(out)):
        pdata.check_row(row, i, PAPER_BETA_BY_SCENE, str(out))
    assert "policy:" in (out / "config.yaml").read_text() and "policy" not in (base / "config.yaml").read_text()


def test_without_usable_samples_the_rows_are_the_rows_without_a_policy(lmdrive_root, tmp_path):
    """Samples that never parse: the rows of an import without a policy plus the on-policy columns; an import
    without a policy has none of them and no policy keys in summary.json."""
    pytest.importorskip("datasets")
    base, out = tmp_path / "base", tmp_path / "unparsable"
    summary = li.import_lmdrive(lmdrive_root, base, li.LMDriveImportConfig(frame_stride=20))
    assert not any(k.startswith("policy") for k in summary)
    assert not any(k in r for r in _rows(base) for k in ON_POLICY)
    li.import_lmdrive(lmdrive_root, out, li.LMDriveImportConfig(frame_stride=20), policy=Scripted(["speed: fast"]))
    rows = _rows(out)
    assert all(r["policy_risk"] == [] for r in rows)
    assert [{k: v for k, v in r.items() if k not in ON_POLICY} for r in rows] == _rows(base)
    with pytest.raises(ValueError, match="not with scenes_only"):
        li.import_lmdrive(lmdrive_root, tmp_path / "s", li.LMDriveImportConfig(), scenes_only=True, policy=Scripted())


def test_cli_policy_errors_are_one_line_and_exit_2(lmdrive_root, tmp_path, capsys):
    from pldpo.cli import main

    out, nomodel = tmp_path / "out", tmp_path / "nomodel"
    nomodel.mkdir()
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--policy", str(nomodel)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"--policy {nomodel}: not a model folder" in err and len(err.splitlines()) == 1
    assert not out.exists()  # refused before the output folder is claimed
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--policy", str(nomodel),
                 "--scenes-only"]) == 2
    assert "not with --scenes-only" in capsys.readouterr().err
    assert main(["import-lmdrive", str(lmdrive_root), "--out", str(out), "--policy-samples", "0",
                 "policy.temperature=0"]) == 2
    err = capsys.readouterr().err
    assert "policy.samples must be >= 1" in err and "policy.temperature must be > 0" in err
