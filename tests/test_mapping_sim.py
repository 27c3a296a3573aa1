"""The whole-pack map end to end in the MuJoCo cell, with the detector double reading the truth."""

import json
import re

import numpy as np
import pytest

pytest.importorskip("mujoco")

from activescrew.cli import main  # noqa: E402
from activescrew.mapping.fusion import FusedScrew  # noqa: E402

SEED = 74  # a small pack (37 screws) keeps this test short


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    folder = tmp_path_factory.mktemp("map")
    out = folder / "map.json"
    code = main(
        [
            "map",
            "--sim",
            "--seed",
            str(SEED),
            "--truth-detector",
            "--json",
            str(out),
            "--report",
            str(folder / "report"),
        ]
    )
    return code, json.loads(out.read_text()), folder


def test_map_json_has_the_issue_keys_and_a_valid_order(mapped):
    code, doc, folder = mapped
    assert code == 0
    screws = doc["screws"]
    assert screws
    for s in screws:
        # the issue's keys, and whether the screw was seen in an aligned view
        assert set(s) == {"id", "class", "position_base_m", "axis_base", "confidence", "views", "order", "aligned"}
        assert isinstance(s["aligned"], bool)
        assert s["class"] in ("hex_screw", "hex_nut")
        assert abs(np.linalg.norm(s["axis_base"]) - 1) < 1e-4
        assert 0 < s["confidence"] <= 1 and s["views"] >= 1
    assert sorted(s["order"] for s in screws) == list(range(len(screws)))
    assert {"total_s", "per_screw_s", "motion_s", "perception_s"} <= set(doc["cycle"])
    assert sum(doc["cycle"]["views_by_phase"].values()) == doc["cycle"]["views"]
    assert doc["cycle"]["unresolved"] == sum(not s["aligned"] for s in screws)
    assert doc["cycle_time_s"] > 0
    assert set(doc["truth"]) >= {"recall", "precision", "median_position_error_mm", "median_axis_error_deg"}
    assert (folder / "report" / "map.png").stat().st_size > 10_000
    plan = json.loads((folder / "report" / "plan.json").read_text())
    assert plan["viewpoints"] and not plan["uncovered"]


def test_map_finds_the_screws_once_each(mapped):
    _, doc, _ = mapped
    truth = doc["truth"]
    # deliberately below the benchmark targets (docs/mapping.md): this guards against regressions
    assert truth["recall"] >= 0.9
    assert truth["precision"] >= 0.9
    assert truth["median_position_error_mm"] < 2.0
    assert truth["median_axis_error_deg"] < 1.0
    positions = np.array([s["position_base_m"] for s in doc["screws"]])
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=2) + np.eye(len(positions))
    assert gaps.min() > 0.005  # no duplicates left in the map


def test_look_past_views_are_taken_where_cables_hide_a_surface(tmp_path, capsys):
    out = tmp_path / "map.json"
    # pack 10001: parts of its surfaces are hidden behind other parts in every planned view
    code = main(["map", "--sim", "--seed", "10001", "--truth-detector", "--look-past-views", "2",
                 "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert 1 <= doc["cycle"]["look_past_views"] <= 2
    assert doc["cycle"]["motion_s"]["look_past"] > 0
    # the printed summary names each motion part with its seconds
    motion = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| arm motion (s)"))
    assert f"look_past {doc['cycle']['motion_s']['look_past']}" in motion and "align" in motion
    assert doc["truth"]["recall"] >= 0.9 and doc["truth"]["precision"] >= 0.9
    assert sorted(s["order"] for s in doc["screws"]) == list(range(len(doc["screws"])))


def test_negative_look_past_views_is_refused():
    with pytest.raises(SystemExit, match="look-past-views"):
        main(["map", "--sim", "--truth-detector", "--look-past-views", "-1"])


def test_negative_confirm_views_is_refused():
    with pytest.raises(SystemExit, match="confirm-views must be >= 0, got -2"):
        main(["map", "--sim", "--truth-detector", "--confirm-views", "-2"])


def test_pattern_gap_views_find_the_cover_screws_a_busbar_rests_on():
    from activescrew.active.truth import SimTruthDetector
    from activescrew.detection.refiner import BoxRefiner
    from activescrew.mapping.scan import MapConfig
    from activescrew.mapping.simulation import map_simulated_pack
    from activescrew.models import DEFAULT_BOX_REFINER
    from activescrew.sim import SimCell

    # pack 10004: a busbar rests on cover screws 34 and 39, which show only from 60-65 deg off their axis
    # at one azimuth; the scan and the look-past views never see them. Their covers' other screws predict
    # them, and one gap view sees both
    with SimCell(10004) as cell:
        result, truth = map_simulated_pack(
            cell, SimTruthDetector(cell), MapConfig(), box_refiner=BoxRefiner.from_checkpoint(DEFAULT_BOX_REFINER)
        )
        hidden = [cell.screws[j].position_base_m for j in (34, 39)]
    assert result.gap_views >= 1 and result.motion_s["gap"] > 0
    for p in hidden:
        assert min(np.linalg.norm(s.position_base_m - p) for s in result.screws) < 0.005
        sources = {o.source for o in result.observations if np.linalg.norm(o.position_base_m - p) < 0.005}
        assert sources == {"gap"}
    assert truth["precision"] == 1.0


def test_negative_gap_views_is_refused():
    with pytest.raises(SystemExit, match="gap-views must be >= 0, got -1"):
        main(["map", "--sim", "--truth-detector", "--gap-views", "-1"])


def test_unknown_tiled_phases_are_refused_by_name():
    from activescrew.mapping.commands import parse_tiled_phases

    with pytest.raises(SystemExit, match=r"--tiled-phases 'scan,aligned': aligned is not a phase"):
        main(["map", "--sim", "--truth-detector", "--tiled-phases", "scan,aligned"])
    assert parse_tiled_phases("none") == ()
    assert parse_tiled_phases(" gap, scan ") == ("gap", "scan")


def _strategy_parser():
    import argparse

    from activescrew.mapping.commands import add_strategy_options

    parser = argparse.ArgumentParser()
    add_strategy_options(parser)
    return parser


def test_the_strategy_options_default_to_the_map_config_and_set_its_fields():
    from dataclasses import replace

    from activescrew.mapping.commands import strategy_config
    from activescrew.mapping.scan import MapConfig

    parser = _strategy_parser()
    assert strategy_config(parser.parse_args([])) == MapConfig()
    args = parser.parse_args(["--look-past-views", "3", "--gap-views", "0", "--tiled-phases", "none",
                              "--confirm-views", "2", "--no-plane-behind", "--no-occluded-box-fit"])
    config = strategy_config(args, MapConfig(revisit=False))
    assert (config.look_past_views, config.pattern.views, config.tiled_phases, config.confirm.views) == (3, 0, (), 2)
    assert not config.plane_behind and not config.occluded_box_fit and not config.revisit
    default = MapConfig()  # the rest of each sub-config kept
    assert replace(config.pattern, views=default.pattern.views) == default.pattern
    assert replace(config.confirm, views=default.confirm.views) == default.confirm


def test_the_mapping_benchmark_takes_the_maps_strategy_options(mapping_benchmark, monkeypatch):
    module = mapping_benchmark
    seen = []

    class Stop(Exception):
        pass

    def run_pack(seed, weights, conf, config, *args, **kwargs):
        seen.append(config)
        raise Stop

    monkeypatch.setattr(module, "run_pack", run_pack)
    with pytest.raises(Stop):
        module.main(["--packs", "1", "--gap-views", "2", "--tiled-phases", "gap", "--no-plane-behind"])
    expected = _strategy_parser().parse_args(["--gap-views", "2", "--tiled-phases", "gap", "--no-plane-behind"])
    from activescrew.mapping.commands import strategy_config

    assert seen == [strategy_config(expected)]
    with pytest.raises(SystemExit, match="--confirm-views must be >= 0, got -1"):
        module.main(["--packs", "1", "--confirm-views", "-1"])


def test_the_mapping_benchmark_can_map_without_box_refinement(mapping_benchmark, monkeypatch, capsys):
    module = mapping_benchmark
    seen = []

    class Stop(Exception):
        pass

    def run_pack(seed, weights, conf, config, refiner, *args, **kwargs):
        seen.append((config.loop.refine_boxes, refiner))
        raise Stop

    monkeypatch.setattr(module, "run_pack", run_pack)
    with pytest.raises(Stop):
        module.main(["--packs", "1", "--no-box-refinement"])
    with pytest.raises(Stop):
        module.main(["--packs", "1"])
    assert seen[0] == (False, None) and seen[1][0] is True and seen[1][1] is not None  # the shipped refiner
    with pytest.raises(SystemExit):
        module.main(["--packs", "1", "--no-box-refinement", "--box-refiner", "depth"])
    assert "--no-box-refinement and --box-refiner exclude each other" in capsys.readouterr().err


def test_screws_under_a_busbar_are_out_of_sight_and_scored_apart():
    from activescrew.mapping.simulation import covered_screws, score_map, screws_in_sight
    from activescrew.sim import SimCell

    # pack 11000: screws 39 and 51 sit under busbars, screw 32 on the open side wall
    with SimCell(11000) as cell:
        assert screws_in_sight(cell, screw_ids=[39, 51, 32]) == {32}
        assert [p.rstrip("0123456789") for p in cell.parts_over_screw(39)] == ["busbar"]
        assert [p.rstrip("0123456789") for p in cell.parts_over_screw(51)] == ["busbar"]
        assert cell.parts_over_screw(32) == []
        covered = covered_screws(cell)
        truth = cell.screws
        found = [
            FusedScrew(t.position_base_m, t.axis_base, t.class_name, 1.0, 1, 0.001, 0.0, True)
            for j, t in enumerate(truth)
            if j not in (39, 51, 32)
        ]
        in_sight = set(range(len(truth))) - {39, 51}
        score = score_map(cell, found, in_sight=in_sight, covered=covered)
    assert score["recall"] == round((len(truth) - 3) / len(truth), 4)
    assert score["recall_in_sight"] == round((len(truth) - 3) / (len(truth) - 2), 4)
    assert score["in_sight_screws"] == len(truth) - 2 and score["precision"] == 1.0
    # the two under busbars are covered, the one on the side wall open; a few of 64, not most
    assert {39, 51} <= covered and 32 not in covered and 2 <= len(covered) <= 10
    n_open = len(truth) - len(covered)
    assert score["covered_screws"] == len(covered)
    assert score["recall_covered"] == round((len(covered) - 2) / len(covered), 4)
    assert score["recall_open"] == round((n_open - 1) / n_open, 4)


def test_the_plans_side_views_are_reached_from_the_start_pose():
    from activescrew.geometry.transforms import invert
    from activescrew.mapping.simulation import plan_for_cell
    from activescrew.sim import SimCell

    # pack 11013's near side faces the robot's base: the first side view chosen before this check had
    # an IK solution, but the straight way to it from the start pose had none, and its screws went unseen
    with SimCell(11013) as cell:
        plan = plan_for_cell(cell)
        assert not plan.uncovered
        sides = [v for v in plan.viewpoints if v.kind == "tilted"]
        assert any("side_near" in v.tiles for v in sides)
        q_start = cell.arm.joint_positions()
        for v in sides:
            cell.arm.set_joints(q_start)
            target = v.T_ref_camera @ invert(cell.arm.T_tcp_camera)
            for _ in range(400):
                if not cell.arm.move_to(target).clamped:
                    break
            assert np.allclose(cell.arm.tcp_pose(), target, atol=1e-5)


class _PrintedHexDetector:
    """The truth double plus a false box on a flat spot of a module cover (a printed hexagon)."""

    SPOT = np.array([0.70, -0.20, 0.076])  # on module0_0 of pack 74, away from its screws, m

    def __init__(self, cell):
        from activescrew.active.truth import SimTruthDetector

        self.cell, self.truth = cell, SimTruthDetector(cell)

    def detect(self, rgb):
        from types import SimpleNamespace

        from activescrew.geometry.transforms import invert, transform_points

        found = self.truth.detect(rgb)
        p = transform_points(invert(self.cell.T_base_camera), self.SPOT)
        k = self.cell.intrinsics
        r = k.fx * 0.005 / p[2]  # a 10 mm wide "head"
        u, v = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        if p[2] <= 0.1 or not (r < u < k.width - r and r < v < k.height - r):
            return found
        return SimpleNamespace(
            boxes_xyxy=np.vstack([found.boxes_xyxy, [[u - r, v - r, u + r, v + r]]]).astype(np.float32),
            scores=np.append(found.scores, 0.9).astype(np.float32),
            labels=np.append(found.labels, 0),
            class_names=[*found.class_names, "hex_screw"],
        )


def test_a_flat_false_detection_is_not_mapped():
    from activescrew.mapping.scan import MapConfig
    from activescrew.mapping.simulation import map_simulated_pack
    from activescrew.sim import SimCell

    nearest = {}
    for min_height in (0.0, MapConfig().min_head_height_m):
        with SimCell(SEED) as cell:
            # look-past views off: the print lies in plain view, and the test stays short
            config = MapConfig(min_head_height_m=min_height, look_past_views=0)
            result, _ = map_simulated_pack(cell, _PrintedHexDetector(cell), config)
        nearest[min_height] = min(float(np.linalg.norm(s.position_base_m - _PrintedHexDetector.SPOT))
                                  for s in result.screws)
    assert nearest[0.0] < 0.005  # without the height check the print becomes a screw
    assert nearest[MapConfig().min_head_height_m] > 0.02


def test_head_height_limits_are_checked():
    from activescrew.mapping.scan import MapConfig

    with pytest.raises(ValueError, match="min_head_height_m"):
        MapConfig(min_head_height_m=0.02, max_head_height_m=0.01)


def test_map_with_the_pack_box_measured_from_an_overview_frame(tmp_path, capsys):
    out = tmp_path / "map.json"
    code = main(["map", "--sim", "--seed", str(SEED), "--truth-detector", "--pack-box", "view",
                 "--look-past-views", "0", "--report", str(tmp_path / "report"), "--json", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "pack box from the view" in printed and "--pack-box " in printed
    doc = json.loads(out.read_text())
    assert doc["truth"]["recall"] >= 0.9 and doc["truth"]["precision"] >= 0.9
    plan = json.loads((tmp_path / "report" / "plan.json").read_text())
    tiles = {t for v in plan["viewpoints"] for t in v["tiles"]}
    assert tiles and all(t.split("[")[0] in {"top", "side_-x", "side_+x", "side_-y", "side_+y"} for t in tiles)


def test_an_overview_frame_that_cuts_the_pack_is_refused_before_mapping(capsys):
    with pytest.raises(SystemExit, match="--pack-box view: .*(image border|move the camera higher)"):
        main(["map", "--sim", "--seed", str(SEED), "--truth-detector", "--pack-box", "view",
              "--overview-height", "0.45"])
    with pytest.raises(SystemExit, match="overview height must be within"):
        main(["map", "--sim", "--truth-detector", "--pack-box", "view", "--overview-height", "5"])
    with pytest.raises(SystemExit, match="expected 6 numbers"):
        main(["map", "--sim", "--truth-detector", "--pack-box", "1,2,3"])


def _real_cell_with_a_simulated_arm(monkeypatch, cell):
    """`map --robot ur --camera realsense` with the UR and RealSense adapters replaced by the cell's."""
    import activescrew.hardware.realsense as realsense
    import activescrew.hardware.ur as ur

    monkeypatch.setattr(ur, "URArm", lambda config: cell.arm)
    monkeypatch.setattr(realsense, "RealSenseCamera", lambda config=None: cell.camera)
    return ["map", "--robot", "ur", "--host", "127.0.0.1", "--camera", "realsense", "--hand-eye", "unused.json",
            "--pack-box", "view"]


def test_real_cell_pack_box_view_refuses_a_cut_view_without_moving(monkeypatch):
    from activescrew.sim import SimCell

    with SimCell(SEED) as cell:  # the start pose, 0.6 m up, shows only part of the pack
        argv = _real_cell_with_a_simulated_arm(monkeypatch, cell)
        q0 = cell.arm.joint_positions().copy()
        with pytest.raises(SystemExit, match="--pack-box view: "):
            main(argv)
        np.testing.assert_array_equal(cell.arm.joint_positions(), q0)


def test_real_cell_pack_box_view_plans_over_the_measured_box(monkeypatch, capsys):
    import activescrew.mapping.plan as plan
    from activescrew.geometry.transforms import look_along
    from activescrew.sim import SimCell

    class Planned(Exception):
        pass

    seen = {}

    def record(patches, *args, **kwargs):
        seen["patches"] = patches
        raise Planned

    monkeypatch.setattr(plan, "plan_scan", record)
    with SimCell(SEED) as cell:
        cx, cy = cell.config.pack_centre_m
        cell.teleport_camera(look_along([0, 0, 1], [cx, cy, 0.0], 1.0, [1, 0, 0]))  # the operator's overview
        argv = _real_cell_with_a_simulated_arm(monkeypatch, cell)
        with pytest.raises(Planned):
            main(argv)
        screws = np.array([s.position_base_m for s in cell.screws])
    assert "pack box from the view" in capsys.readouterr().out
    top = next(p for p in seen["patches"] if p.name == "top")
    lo = top.centre_m[:2] - np.array(top.half_extent_m)
    hi = top.centre_m[:2] + np.array(top.half_extent_m)
    assert np.all(screws[:, :2] >= lo) and np.all(screws[:, :2] <= hi)
    assert screws[:, 2].max() <= top.centre_m[2]


def test_real_cell_pack_box_view_without_a_frame_is_a_clear_error(monkeypatch):
    from activescrew.hardware.interfaces import FrameError
    from activescrew.sim import SimCell

    with SimCell(SEED) as cell:
        argv = _real_cell_with_a_simulated_arm(monkeypatch, cell)

        def no_frame():
            raise FrameError("no frames for 5 s")

        monkeypatch.setattr(cell.camera, "read", no_frame)
        with pytest.raises(SystemExit, match="--pack-box view: no frame from the camera: no frames for 5 s"):
            main(argv)


class _VerdictDetector:
    """The truth double, with a verifier's verdict beside each box: one screw's class swapped, the others
    confirmed (what ``detection.verifier.VerifiedDetector.detect_rgbd`` returns)."""

    def __init__(self, cell, target):
        from activescrew.active.truth import SimTruthDetector

        self.cell, self.truth, self.target = cell, SimTruthDetector(cell), target

    def detect(self, rgb):
        raise TypeError("needs depth")

    def detect_rgbd(self, rgb, depth_m):
        from dataclasses import replace

        from activescrew.geometry.transforms import invert, transform_points

        found = self.truth.detect(rgb)
        p = transform_points(invert(self.cell.T_base_camera), self.target.position_base_m)
        k = self.cell.intrinsics
        u, v = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        other = {"hex_screw": "hex_nut", "hex_nut": "hex_screw"}
        verdict = [
            (other[name] if x1 <= u <= x2 and y1 <= v <= y2 else name, 0.9)
            for (x1, y1, x2, y2), name in zip(found.boxes_xyxy, found.class_names, strict=True)
        ]
        return replace(found, verified=verdict)


def test_the_final_map_takes_the_verifiers_verdict_and_the_scan_the_detectors():
    from activescrew.mapping.fusion import FusionConfig, fuse
    from activescrew.mapping.scan import MapConfig
    from activescrew.mapping.simulation import map_simulated_pack
    from activescrew.sim import SimCell

    with SimCell(SEED) as cell:
        target = cell.screws[0]
        config = MapConfig(look_past_views=0)
        result, _ = map_simulated_pack(cell, _VerdictDetector(cell, target), config)
    assert result.observations and all(o.verified is not None for o in result.observations)
    assert {o.source for o in result.observations} >= {"scan", "align"}  # both paths carry the verdict

    def class_at(screws):
        s = min(screws, key=lambda s: float(np.linalg.norm(s.position_base_m - target.position_base_m)))
        assert np.linalg.norm(s.position_base_m - target.position_base_m) < 0.005
        return s.class_name

    swapped = {"hex_screw": "hex_nut", "hex_nut": "hex_screw"}[target.class_name]
    assert class_at(result.screws) == swapped
    own = fuse(list(result.observations), FusionConfig(use_verifier=False))
    assert class_at(own) == target.class_name


def _nothing_may_run(monkeypatch):
    """--plan-only must neither scan nor load a detector."""
    import activescrew.active.commands as commands
    import activescrew.mapping.scan as scan

    def refuse(*args, **kwargs):
        raise AssertionError("--plan-only ran what it must not")

    monkeypatch.setattr(scan.PackMapper, "run", refuse)
    monkeypatch.setattr(commands, "load_detector", refuse)


def test_plan_only_in_simulation_writes_the_plan_and_moves_nothing(tmp_path, capsys, monkeypatch):
    _nothing_may_run(monkeypatch)
    report, out = tmp_path / "report", tmp_path / "plan.json"
    assert main(["map", "--sim", "--seed", str(SEED), "--plan-only", "--report", str(report), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    plan = json.loads(out.read_text())
    assert plan == json.loads((report / "plan.json").read_text()) and plan["uncovered"] == []
    assert (report / "plan.png").stat().st_size > 10_000 and not (report / "map.json").exists()
    rows = [line for line in printed.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == len(plan["viewpoints"]) > 3
    assert "--plan-only: nothing moved" in printed


def test_plan_only_on_the_real_cell_plans_from_the_arm_without_moving_it(tmp_path, monkeypatch, capsys):
    from activescrew.geometry.transforms import look_along
    from activescrew.sim import SimCell

    _nothing_may_run(monkeypatch)
    with SimCell(SEED) as cell:
        cx, cy = cell.config.pack_centre_m
        cell.teleport_camera(look_along([0, 0, 1], [cx, cy, 0.0], 1.0, [1, 0, 0]))  # the operator's overview
        argv = _real_cell_with_a_simulated_arm(monkeypatch, cell)
        q0 = cell.arm.joint_positions().copy()
        code = main([*argv, "--plan-only", "--report", str(tmp_path)])
        np.testing.assert_array_equal(cell.arm.joint_positions(), q0)
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert code == (1 if plan["uncovered"] else 0) and plan["viewpoints"]
    assert "pack box from the view" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("fault", "message"),
    [("protective stop", r"ArmError: UR arm halted: protective stop"), ("ctrl-c", r"interrupted \(Ctrl-C\)")],
)
def test_a_fault_midway_stops_the_map_and_keeps_what_was_seen(tmp_path, monkeypatch, capsys, fault, message):
    from activescrew.hardware.interfaces import ArmError
    from activescrew.sim.cell import SimArm, SimCamera

    calls = {"move": 0, "read": 0}
    move, read = SimArm.move_to, SimCamera.read

    def failing_move(self, T):
        calls["move"] += 1
        if fault == "protective stop" and calls["move"] > 60:
            raise ArmError("UR arm halted: protective stop")
        return move(self, T)

    def failing_read(self):
        calls["read"] += 1
        if fault == "ctrl-c" and calls["read"] > 6:
            raise KeyboardInterrupt
        return read(self)

    monkeypatch.setattr(SimArm, "move_to", failing_move)
    monkeypatch.setattr(SimCamera, "read", failing_read)
    stops = []
    monkeypatch.setattr(SimArm, "stop", lambda self: stops.append(True))
    out = tmp_path / "map.json"
    assert main(["map", "--sim", "--seed", str(SEED), "--truth-detector", "--json", str(out)]) == 3
    doc = json.loads(out.read_text())
    assert re.search(message, doc["stopped"]) and doc["screws"]  # what the first views saw is kept
    assert doc["truth"]["precision"] >= 0.9
    printed = capsys.readouterr()
    assert re.search(message, printed.err) and "stopped early" in printed.out
    stopped_after = calls["move"] if fault == "protective stop" else calls["read"]
    assert stopped_after == (61 if fault == "protective stop" else 7)  # nothing was tried after the fault
    assert stops  # and the arm was told to stop


class _TileAwareTruth:
    """The truth double with a ``tiled`` version (as a network ``Detector`` has) that adds a box on a flat
    spot, so that the views detected through the tiles can be told apart."""

    def __init__(self, cell):
        self.plain, self.tiled_calls = _PrintedHexDetector(cell).truth, []
        self.with_print = _PrintedHexDetector(cell)

    def detect(self, rgb):
        return self.plain.detect(rgb)

    def tiled(self, zoom, max_box_px):
        self.tiled_calls.append((zoom, max_box_px))
        return self.with_print


def test_the_views_of_the_tiled_phases_are_detected_through_the_tiles():
    from activescrew.mapping.scan import MapConfig, PackMapper
    from activescrew.mapping.simulation import plan_for_cell
    from activescrew.sim import SimCell

    with SimCell(SEED) as cell:
        looking_down = np.diag([1.0, -1.0, -1.0, 1.0])  # camera z along -z of the base
        looking_down[:3, 3] = _PrintedHexDetector.SPOT + [0.0, 0.0, 0.4]
        cell.teleport_camera(looking_down, check_collisions=False)
        counts = {}
        for phases in ((), ("look_past",), ("scan", "look_past")):
            detector = _TileAwareTruth(cell)
            config = MapConfig(tiled_phases=phases, tile_zoom=2.0, tile_max_box_px=30.0)
            mapper = PackMapper(detector, cell.camera, cell.arm, plan_for_cell(cell, config), config)
            assert detector.tiled_calls == ([(2.0, 30.0)] if phases else [])
            for phase in ("scan", "look_past", "gap"):
                mapper._capture_view(phase)
            counts[phases] = [view["detections"] for view in mapper.views]
        truth_only = PackMapper(_PrintedHexDetector(cell), cell.camera, cell.arm, plan_for_cell(cell))
    assert truth_only.tiled_detector is None  # a detector without ``tiled``: no tiles, whatever the phases
    plain = counts[()]
    assert plain[0] == plain[1] == plain[2]  # the same frame three times
    assert counts[("look_past",)] == [plain[0], plain[0] + 1, plain[0]]  # only look_past has the print
    assert counts[("scan", "look_past")] == [plain[0] + 1, plain[0] + 1, plain[0]]
    with pytest.raises(ValueError, match=r"tiled_phases: \['align'\] not among"):
        MapConfig(tiled_phases=("align",))
