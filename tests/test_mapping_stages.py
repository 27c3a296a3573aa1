"""Mapping in stages: the surfaces a removed part covered, joining the stages' maps, and the simulated
cell's removable parts."""

import dataclasses

import numpy as np
import pytest

from activescrew.mapping.fusion import FusedScrew, Observation
from activescrew.mapping.plan import ScanPlan, SurfacePatch
from activescrew.mapping.scan import MapResult
from activescrew.mapping.stages import combine_stages, empty_stage, new_entries, on_a_seat, patches_under

UP = np.array([0.0, 0.0, 1.0])
EX = np.array([1.0, 0.0, 0.0])


def box_corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def module_top(name="module0_0", centre=(0.6, 0.0, 0.1), half=(0.1, 0.15)):
    return SurfacePatch(name, np.array(centre, dtype=float), UP, EX, half)


def test_the_patch_under_a_part_is_its_footprint_grown_and_cut_to_the_surface():
    top = module_top()
    # a busbar 32 mm wide, 8-11 mm over the module top, running off its +y edge
    bar = box_corners((0.59, 0.1, 0.108), (0.622, 0.2, 0.111))
    (patch,) = patches_under(bar, [top], "busbar_3", margin_m=0.02)
    assert patch.name == "module0_0 under busbar_3"
    np.testing.assert_allclose(patch.normal, UP)
    # x: 0.59-0.622 grown by 20 mm each side; y: from 0.1 - 0.02 to the module edge at 0.15
    np.testing.assert_allclose(patch.centre_m, [0.606, 0.115, 0.1], atol=1e-12)
    np.testing.assert_allclose(patch.half_extent_m, [0.036, 0.035], atol=1e-12)
    corners = patch.corners()
    assert corners[:, 1].max() == pytest.approx(0.15) and corners[:, 1].min() == pytest.approx(0.08)


def test_no_patch_where_the_part_did_not_lie_over_the_surface():
    top = module_top()
    side = SurfacePatch("side_near", np.array([0.5, 0.0, 0.05]), -EX, np.array([0.0, 1.0, 0.0]), (0.3, 0.05))
    above = box_corners((0.59, -0.02, 0.108), (0.622, 0.02, 0.111))
    assert [p.name for p in patches_under(above, [top, side], "bar")] == ["module0_0 under bar"]  # behind the wall
    below = box_corners((0.59, -0.02, 0.05), (0.622, 0.02, 0.06))
    assert patches_under(below, [top], "bar") == []
    high = box_corners((0.59, -0.02, 0.2), (0.622, 0.02, 0.21))  # 10 cm up: not resting on it
    assert patches_under(high, [top], "bar", max_gap_m=0.05) == []
    beside = box_corners((0.8, -0.02, 0.108), (0.832, 0.02, 0.111))  # 100 mm past the edge
    assert patches_under(beside, [top], "bar") == []


def test_bad_part_corners_are_refused_by_name():
    with pytest.raises(ValueError, match="busbar_7"):
        patches_under(np.full((8, 3), np.nan), [module_top()], "busbar_7")
    with pytest.raises(ValueError, match="busbar_7"):
        patches_under(np.zeros((0, 3)), [module_top()], "busbar_7")


def screw(position, cls="hex_screw", view_id=0):
    p = np.asarray(position, dtype=float)
    o = Observation(p, UP.copy(), cls, 0.9, view_id, np.eye(4))
    return FusedScrew(p, UP.copy(), cls, 0.9, 1, 0.0005, 0.0, True, observations=[o])


def stage_result(screws, views, motion, unresolved=()):
    # fusion hands out copies of the observations: the screws' are not the same objects as the map's list
    observations = [dataclasses.replace(o) for s in screws for o in s.observations]
    plan = ScanPlan(viewpoints=[], base_positions=[np.eye(4)], tiles=[])
    return MapResult(
        screws=screws, order=list(range(len(screws)))[::-1], plan=plan, observations=observations,
        views=[{"id": i, "phase": "scan", "detections": 1, "T_ref_camera": np.eye(4).tolist()} for i in range(views)],
        loops=[{"phase": "align", "outcome": "converged"}], motion_s=motion, full_speed_motion_s=dict(motion),
        perception_ms={"capture": 10.0}, skipped_viewpoints=["viewpoint 3: unreachable"], flagged_for_revisit=1,
        look_past_views=2, confirmation_views=0, unresolved=list(unresolved), tool_path_m=0.0, tool_path_cost=0.0,
    )


def test_a_later_stage_adds_only_screws_no_earlier_entry_is_near():
    earlier = [screw((0.5, 0.0, 0.1)), screw((0.6, 0.0, 0.1))]
    later = [screw((0.5, 0.006, 0.1), "hex_nut"), screw((0.6, 0.0, 0.114)), screw((0.55, 0.0, 0.1))]
    assert new_entries(earlier, later, 0.010) == [1, 2]  # within 10 mm of an earlier one, any class: seen again
    assert new_entries([], later, 0.010) == [0, 1, 2]


def test_a_later_stage_does_not_take_the_seat_of_a_removed_nut_for_a_screw():
    nut = screw((0.6, 0.0, 0.13), "hex_nut")  # a busbar nut's top, taken out with the busbar
    later = [
        screw((0.6, 0.005, 0.115)),  # on the standoff it sat on: 5 mm off its axis, 15 mm lower
        screw((0.6, 0.03, 0.1)),  # a cover screw the busbar hid, 30 mm beside the axis
        screw((0.6, 0.0, 0.2)),  # far above the old top
        screw((0.6, 0.0, 0.06)),  # more than 5 cm below
    ]
    assert new_entries([], later, 0.010, seats=[nut]) == [1, 2, 3]
    assert new_entries([], later, 0.010) == [0, 1, 2, 3]
    assert on_a_seat((0.6, 0.014, 0.12), [nut], 0.015) and not on_a_seat((0.6, 0.016, 0.12), [nut], 0.015)


def test_stages_join_into_one_map_in_unscrewing_order():
    first = stage_result([screw((0.5, 0.0, 0.1), view_id=0), screw((0.7, 0.0, 0.1), view_id=1)], 2,
                         {"scan": 3.0, "align": 1.0})
    # stage 2 sees the first stage's screw at 0.7 again and two screws the busbar covered
    second = stage_result(
        [screw((0.7, 0.001, 0.1), view_id=0), screw((0.9, 0.0, 0.1), view_id=1), screw((0.75, 0.0, 0.1), view_id=1)],
        2, {"scan": 2.0, "look_past": 0.5}, unresolved=[1],
    )
    result = combine_stages([first, second], [["busbar_15"]], radius_m=0.010, turn_cost_m_per_rad=0.2)
    # a nut taken out at 0.9 m: stage 2's screw there is its seat, not a screw
    seated = combine_stages([first, second], [["busbar_15"]], 0.010, 0.2, unscrewed=[[screw((0.9, 0.0, 0.11))]])
    assert [tuple(np.round(s.position_base_m, 3)) for s in seated.screws][2:] == [(0.75, 0.0, 0.1)]
    with pytest.raises(ValueError, match="need as many lists of unscrewed fasteners, got 2"):
        combine_stages([first, second], [["busbar_15"]], 0.010, 0.2, unscrewed=[[], []])
    assert [tuple(np.round(s.position_base_m, 3)) for s in result.screws] == [
        (0.5, 0.0, 0.1), (0.7, 0.0, 0.1), (0.9, 0.0, 0.1), (0.75, 0.0, 0.1)
    ]
    assert result.stage_of_screw == [1, 1, 2, 2]
    assert sorted(result.order) == [0, 1, 2, 3]
    # the first stage's order first; the second's from where it ended (0.5 m), nearest first
    assert result.order == [1, 0, 3, 2]
    assert result.tool_path_m == pytest.approx(0.2 + 0.25 + 0.15)
    assert result.unresolved == [2]
    # view ids count on, and the added screws' observations point at their views
    assert [v["id"] for v in result.views] == [0, 1, 2, 3] and [v["stage"] for v in result.views] == [1, 1, 2, 2]
    assert sorted(o.view_id for o in result.observations) == [0, 1, 2, 3, 3]
    assert [o.view_id for o in result.screws[2].observations] == [3]
    assert result.motion_s == {"scan": 5.0, "align": 1.0, "look_past": 0.5}
    assert result.perception_ms == {"capture": 20.0}
    assert result.skipped_viewpoints == ["viewpoint 3: unreachable", "stage 2: viewpoint 3: unreachable"]
    assert (result.flagged_for_revisit, result.look_past_views, len(result.loops)) == (2, 4, 2)
    payload = result.to_json()
    assert [s["stage"] for s in payload["screws"]] == [1, 1, 2, 2]
    assert payload["stages"] == [
        {"stage": 1, "removed_before": [], "screws": 2, "views": 2, "views_by_phase": {"scan": 2}, "cycle_s": 4.01},
        {"stage": 2, "removed_before": ["busbar_15"], "screws": 2, "views": 2, "views_by_phase": {"scan": 2},
         "cycle_s": 2.51},
    ]
    assert payload["cycle"]["total_s"] == pytest.approx(4.01 + 2.51)
    assert [payload["screws"][i]["order"] for i in result.order] == [0, 1, 2, 3]


def test_one_stage_maps_carry_no_stage_fields_and_mismatched_stages_are_refused():
    first = stage_result([screw((0.5, 0.0, 0.1))], 1, {"scan": 1.0})
    alone = combine_stages([first], [], 0.01, 0.2)
    assert alone.stage_of_screw == [1] and alone.to_json()["stages"][0]["removed_before"] == []
    payload = first.to_json()
    assert "stages" not in payload and "stage" not in payload["screws"][0]
    with pytest.raises(ValueError, match="2 stages need 1 lists of removed parts, got 0"):
        combine_stages([first, empty_stage(first.plan)], [], 0.01, 0.2)
    with pytest.raises(ValueError, match="no stage results"):
        combine_stages([], [], 0.01, 0.2)
    empty = combine_stages([first, empty_stage(first.plan)], [["hv_cover"]], 0.01, 0.2)
    assert empty.stage_of_screw == [1] and empty.to_json()["stages"][1] == {
        "stage": 2, "removed_before": ["hv_cover"], "screws": 0, "views": 0, "views_by_phase": {}, "cycle_s": 0.0
    }


# --- the simulated cell -------------------------------------------------------------------------------


def test_the_cell_takes_off_a_busbar_with_its_nuts_and_uncovers_the_screws_under_it():
    pytest.importorskip("mujoco")
    from activescrew.geometry.transforms import look_along
    from activescrew.mapping.plan import patches_from_pack
    from activescrew.mapping.simulation import entries_for_fasteners
    from activescrew.sim import SimCell

    # pack 11000: cover screws 39 and 44 under one busbar (busbar128), 51 and 56 under another
    with SimCell(11000) as cell:
        parts = cell.removable_parts()
        assert "tilted_bracket" in parts
        bars = [name for name in parts if name.startswith("busbar_")]
        assert bars and all(len(parts[name]) == 2 for name in bars)
        assert all(cell.screws[j].class_name == "hex_nut" for name in bars for j in parts[name])
        bar = next(name for name in bars if _covers(cell, name, 39))
        nuts = parts[bar]
        truth = cell.screws
        held = [FusedScrew(truth[j].position_base_m, truth[j].axis_base, truth[j].class_name, 1.0, 1, 0.001,
                           0.0, True) for j in nuts]
        assert entries_for_fasteners(cell, nuts, held[::-1]) == held
        assert entries_for_fasteners(cell, nuts, held[:1]) is None
        wrong_class = [FusedScrew(s.position_base_m, s.axis_base, "hex_screw", 1.0, 1, 0.001, 0.0, True) for s in held]
        assert entries_for_fasteners(cell, nuts, wrong_class) is None
        nut = truth[nuts[0]]
        T_over_nut = look_along(nut.axis_base, nut.head_top_base_m, 0.3, EX)
        cell.teleport_camera(T_over_nut, check_collisions=False)
        cell.capture()
        assert cell.ground_truth()[nuts[0]].box_xyxy is not None
        corners = cell.part_corners_base(bar)
        under = patches_under(corners, patches_from_pack(cell.pack), bar)
        assert under and all(p.name.endswith(f"under {bar}") for p in under)
        assert sorted(cell.remove_part(bar)) == sorted(nuts)
        assert cell.removed_parts == [bar] and bar not in cell.removable_parts()
        assert cell.parts_over_screw(39) == [] and cell.parts_over_screw(44) == []
        assert cell.parts_over_screw(51) != []  # the other busbar is still on
        # the nuts went with the bar: the same view straight down at one shows nothing of it now
        cell.capture()
        assert cell.ground_truth()[nuts[0]].box_xyxy is None
        assert len(cell.screws) == len(truth)  # the truth still lists them
        with pytest.raises(ValueError, match="already removed"):
            cell.remove_part(bar)
        with pytest.raises(ValueError, match="not a removable part"):
            cell.remove_part("module0_0")


def _covers(cell, part, screw_id):
    """True when the part's geoms are what the rays up the screw's axis meet."""
    geoms = set(cell.pack.removable_parts[part])
    return bool(geoms & set(cell.parts_over_screw(screw_id)))


def test_map_in_stages_finds_a_cover_screw_only_once_its_busbar_is_off(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    import json

    from activescrew.cli import main
    from activescrew.mapping import simulation
    from activescrew.sim import SimCell

    kept = []
    staged = simulation.map_simulated_pack_in_stages

    def keep(*args, **kwargs):
        kept.append(staged(*args, **kwargs)[0])
        return kept[-1], simulation.score_map(args[0], kept[-1].screws)

    monkeypatch.setattr(simulation, "map_simulated_pack_in_stages", keep)
    out = tmp_path / "map.json"
    code = main(["map", "--sim", "--seed", "11000", "--truth-detector", "--stages", "2", "--json", str(out),
                 "--report", str(tmp_path / "report")])
    payload = json.loads(out.read_text())
    assert code in (0, 2)
    assert (tmp_path / "report" / "map.png").exists()
    with SimCell(11000) as cell:
        truth = cell.screws
        over_39 = next(name for name in cell.pack.removable_parts if _covers(cell, name, 39))
    stages = payload["stages"]
    assert [s["stage"] for s in stages] == [1, 2] and over_39 in stages[1]["removed_before"]
    assert sum(s["screws"] for s in stages) == len(payload["screws"])
    assert stages[1]["views"] > 0
    # screw 39 sits under that busbar, out of sight of every reachable view: the second stage maps it
    near_39 = [s for s in payload["screws"]
               if np.linalg.norm(np.array(s["position_base_m"]) - truth[39].position_base_m) < 0.005]
    assert len(near_39) == 1 and near_39[0]["stage"] == 2 and near_39[0]["class"] == "hex_screw"
    # the busbar's nuts were mapped in the first stage, before it came off
    for j, t in enumerate(truth):
        if t.surface_name == over_39:
            assert any(s["stage"] == 1 and s["class"] == "hex_nut"
                       and np.linalg.norm(np.array(s["position_base_m"]) - t.position_base_m) < 0.005
                       for s in payload["screws"]), j
    # one order over both stages, the first stage's screws first
    by_order = sorted(payload["screws"], key=lambda s: s["order"])
    assert sorted(s["order"] for s in payload["screws"]) == list(range(len(payload["screws"])))
    assert [s["stage"] for s in by_order] == sorted(s["stage"] for s in by_order)
    assert payload["truth"]["recall"] >= 0.98 and payload["truth"]["precision"] >= 0.98
    # the second stage aligns with no screw the first mapped
    (result,) = kept
    first = [s.position_base_m for s, stage in zip(result.screws, result.stage_of_screw, strict=True) if stage == 1]
    later_loops = [r for r in result.loops if r["stage"] == 2]
    assert all(min(np.linalg.norm(np.array(r["target_m"]) - p) for p in first) > 0.015 for r in later_loops)
    assert {v["phase"] for v in result.views if v["stage"] == 2} >= {"scan"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sim", "--stages", "0"], "--stages must be at least 1, got 0"),
        (["--sim", "--stages", "2", "--plan-only"], "--stages: --plan-only plans the first stage only"),
        (["--sim", "--stages", "2", "--pack-box", "view"], "it needs the pack's true surfaces, not --pack-box"),
        (["--robot", "ur", "--stages", "2", "--pack-box", "0,0,0,1,1,1"], "--stages exists only in simulation"),
    ],
)
def test_bad_stage_options_are_refused_before_anything_moves(args, message):
    from activescrew.cli import main

    with pytest.raises(SystemExit, match=message):
        main(["map", *args])


def test_the_mapping_benchmark_maps_in_the_stages_asked_for(mapping_benchmark, monkeypatch, capsys):
    module = mapping_benchmark
    seen = []

    class Stop(Exception):
        pass

    def run_pack(*args, **kwargs):
        seen.append(args[8] if len(args) > 8 else kwargs.get("stages", 1))
        raise Stop

    monkeypatch.setattr(module, "run_pack", run_pack)
    for argv, stages in ((["--packs", "1"], 1), (["--packs", "1", "--stages", "3"], 3)):
        with pytest.raises(Stop):
            module.main(argv)
        assert seen[-1] == stages
    for argv, message in ((["--stages", "0"], "--stages must be at least 1, got 0"),
                          (["--stages", "2", "--pack-box-from-view"], "not --pack-box-from-view")):
        with pytest.raises(SystemExit):
            module.main(argv)
        assert message in capsys.readouterr().err
