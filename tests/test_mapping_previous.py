"""`map --previous MAP_JSON`: the next stage of a map on the real cell, after parts came off, joined to
the map written before (and the same in simulation with --taken-off)."""

import json
import re

import numpy as np
import pytest

from activescrew.mapping.fusion import FusedScrew
from activescrew.mapping.plan import ScanPlan
from activescrew.mapping.scan import MapResult
from activescrew.mapping.stages import combine_stages, map_from_json, read_map_json, screws_from_json

UP = np.array([0.0, 0.0, 1.0])
PACK = 11000  # screw 39 lies under a busbar, out of sight of every reachable view until the busbar is off
HIDDEN = 39


def entry(position, cls="hex_screw", axis=UP, aligned=True):
    return FusedScrew(np.array(position, dtype=float), np.asarray(axis, dtype=float), cls, 0.9, 2, 0.001, 3.0,
                      aligned)


def stage_map(screws, phases=("scan", "scan", "align"), motion=1.0):
    views = [{"id": i, "phase": p, "T_ref_camera": np.eye(4).tolist()} for i, p in enumerate(phases)]
    return MapResult(
        screws=screws, order=list(range(len(screws)))[::-1], plan=ScanPlan([], [np.eye(4)], []), observations=[],
        views=views, loops=[{"phase": "scan", "outcome": "converged", "target_m": [0, 0, 0]}],
        motion_s={"scan": motion}, full_speed_motion_s={"scan": motion / 5}, perception_ms={"detect": 250.0},
        skipped_viewpoints=[], flagged_for_revisit=1, look_past_views=0, confirmation_views=0,
        unresolved=[i for i, s in enumerate(screws) if not s.aligned], tool_path_m=0.1, tool_path_cost=0.1,
    )


def test_a_map_json_reads_back_as_the_map_it_was(tmp_path):
    first = stage_map([entry([0.5, 0.0, 0.1]), entry([0.6, 0.0, 0.1], "hex_nut", aligned=False)])
    second = stage_map([entry([0.7, 0.1, 0.1])], phases=("scan",), motion=2.0)
    joined = combine_stages([first, second], [["busbar_3"]], 0.01, 0.2)
    path = tmp_path / "map.json"
    path.write_text(json.dumps(joined.to_json()))
    back = map_from_json(read_map_json(path), joined.plan)
    for mine, theirs in zip(back.screws, joined.screws, strict=True):
        np.testing.assert_allclose(mine.position_base_m, theirs.position_base_m, atol=1e-6)
        np.testing.assert_allclose(mine.axis_base, theirs.axis_base, atol=1e-6)
        assert (mine.class_name, mine.views, mine.aligned) == (theirs.class_name, theirs.views, theirs.aligned)
    assert back.order == joined.order and back.stage_of_screw == [1, 1, 2]
    assert back.removed_parts == [["busbar_3"]] and back.unresolved == [1]
    assert back.cycle_time_s == pytest.approx(joined.cycle_time_s, abs=2e-3)
    again = back.to_json()
    assert again["stages"] == joined.to_json()["stages"]
    assert again["screws"] == joined.to_json()["screws"]
    assert {k: again["cycle"][k] for k in ("views", "views_by_phase", "active_loops", "flagged_for_revisit")} == {
        "views": 4, "views_by_phase": {"scan": 3, "align": 1}, "active_loops": 2, "flagged_for_revisit": 2}


def test_the_next_stage_after_a_read_map_is_numbered_on_and_skips_what_it_saw_again(tmp_path):
    first = stage_map([entry([0.5, 0.0, 0.1]), entry([0.6, 0.0, 0.1], "hex_nut")])
    second = stage_map([entry([0.7, 0.1, 0.1])], phases=("scan",))
    path = tmp_path / "map.json"
    path.write_text(json.dumps(combine_stages([first, second], [["busbar_3"]], 0.01, 0.2).to_json()))
    earlier = map_from_json(read_map_json(path), second.plan)
    # the third stage sees a stage-1 screw again (4 mm off), the standoff under the removed nut, and a new one
    third = stage_map([entry([0.504, 0.0, 0.1]), entry([0.6, 0.0, 0.09]), entry([0.8, 0.2, 0.1], "hex_nut")],
                      phases=("scan", "scan"))
    joined = combine_stages([earlier, third], [["cover"]], 0.01, 0.2, [earlier.screws])
    assert joined.stage_of_screw == [1, 1, 2, 3] and joined.removed_parts == [["busbar_3"], ["cover"]]
    np.testing.assert_allclose(joined.screws[3].position_base_m, [0.8, 0.2, 0.1])
    assert joined.order[:3] == earlier.order and sorted(joined.order) == [0, 1, 2, 3]
    blocks = joined.to_json()["stages"]
    assert [b["views"] for b in blocks] == [3, 1, 2] and blocks[2]["removed_before"] == ["cover"]


def good_doc():
    return {"screws": [{"id": 0, "class": "hex_screw", "position_base_m": [0.5, 0.0, 0.1], "axis_base": [0, 0, 1],
                        "confidence": 0.9, "views": 2, "order": 0}]}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("screws"), "no 'screws' list"),
        (lambda d: d["screws"][0].pop("axis_base"), r"screws\[0\]: missing axis_base"),
        (lambda d: d["screws"][0].update(position_base_m=[0.5, 0.0]), r"screws\[0\].position_base_m .*3 finite"),
        (lambda d: d["screws"][0].update(position_base_m=[0.5, "x", 0.1]), r"position_base_m"),
        (lambda d: d["screws"][0].update(axis_base=[0, 0, 2]), r"axis_base: expected a unit vector.*length 2"),
        (lambda d: d["screws"][0].update(confidence=1.5), r"confidence: expected a number in \[0, 1\], got 1.5"),
        (lambda d: d["screws"][0].update(stage=2), "a screw of stage 2, but the stages block lists 0"),
        (lambda d: d["screws"].append(dict(d["screws"][0], id=1)), r"screws\[1\].order: 0 is also another"),
        (lambda d: d.update(cycle={"motion_s": {"scan": -1}}), r"cycle.motion_s: .*seconds >= 0"),
        (lambda d: d.update(stages=[{"stage": 1}, {"stage": 2, "removed_before": "bar"}]),
         r"stages\[1\].removed_before: expected a list"),
    ],
)
def test_a_bad_previous_map_is_refused_naming_the_file_and_field(tmp_path, edit, message):
    doc = good_doc()
    edit(doc)
    path = tmp_path / "stage1.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"stage1.json: .*{message}|stage1.json: {message}"):
        read_map_json(path)


def test_an_unreadable_previous_map_is_refused(tmp_path):
    with pytest.raises(ValueError, match="missing.json: no such file"):
        read_map_json(tmp_path / "missing.json")
    (tmp_path / "cut.json").write_text('{"screws": [')
    with pytest.raises(ValueError, match=r"cut.json: not JSON \(line 1"):
        read_map_json(tmp_path / "cut.json")
    path = tmp_path / "edited.json"
    doc = good_doc()
    doc["screws"].append(dict(doc["screws"][0], id=7, order=5, position_base_m=[0.6, 0.0, 0.1]))
    path.write_text(json.dumps(doc))  # an entry deleted by hand leaves gaps in ids and order: fine
    assert [s.position_base_m[0] for s in screws_from_json(read_map_json(path))] == [0.5, 0.6]


def _previous_from_truth(cell, path, leave_out=()):
    """A map.json holding every fastener of the pack but ``leave_out``, where the truth puts it."""
    screws = [{"id": k, "class": t.class_name, "position_base_m": t.position_base_m.tolist(),
               "axis_base": t.axis_base.tolist(), "confidence": 1.0, "views": 1, "order": k}
              for k, t in enumerate(s for j, s in enumerate(cell.screws) if j not in leave_out)]
    path.write_text(json.dumps({"screws": screws, "cycle": {"motion_s": {"scan": 10.0}, "views": 5}}))
    return screws


def _part_over(cell, screw_id):
    return next(name for name, geoms in cell.pack.removable_parts.items()
                if set(geoms) & set(cell.parts_over_screw(screw_id)))


def _check_next_stage(payload, earlier, hidden):
    """The map of the stage after ``earlier``: those entries unchanged and first in the order, and one
    new entry at the screw the part hid."""
    first = [s for s in payload["screws"] if s["stage"] == 1]
    later = [s for s in payload["screws"] if s["stage"] == 2]
    np.testing.assert_allclose([s["position_base_m"] for s in first], [s["position_base_m"] for s in earlier],
                               atol=1e-6)  # map.json rounds to the micrometre
    assert sorted(s["order"] for s in first) == list(range(len(first)))
    assert len(later) == 1 and later[0]["class"] == hidden.class_name
    assert np.linalg.norm(np.array(later[0]["position_base_m"]) - hidden.position_base_m) < 0.005
    assert later[0]["order"] == len(first)
    assert [b["stage"] for b in payload["stages"]] == [1, 2] and payload["stages"][1]["views"] > 0


def test_map_previous_in_simulation_takes_the_part_off_and_adds_the_screw_under_it(tmp_path, capsys):
    from activescrew.cli import main
    from activescrew.sim import SimCell

    with SimCell(PACK) as cell:
        bar = _part_over(cell, HIDDEN)
        hidden = cell.screws[HIDDEN]
        earlier = _previous_from_truth(cell, tmp_path / "stage1.json", leave_out={HIDDEN})
    out = tmp_path / "stage2.json"
    code = main(["map", "--sim", "--seed", str(PACK), "--truth-detector", "--previous", str(tmp_path / "stage1.json"),
                 "--taken-off", bar, "--json", str(out), "--report", str(tmp_path / "report")])
    assert code == 0 and (tmp_path / "report" / "map.png").exists()
    payload = json.loads(out.read_text())
    _check_next_stage(payload, earlier, hidden)
    assert payload["stages"][1]["removed_before"] == [bar]
    assert payload["truth"]["recall"] == 1.0 and payload["truth"]["precision"] == 1.0
    assert re.search(rf"\| stage 2: screws added \(after taking off\) +\| 1 \({bar}\) \|", capsys.readouterr().out)


def test_the_real_cell_maps_the_next_stage_over_the_box_it_is_given(tmp_path, monkeypatch):
    import activescrew.active.commands as commands
    import activescrew.hardware.realsense as realsense
    import activescrew.hardware.ur as ur
    from activescrew.active.truth import SimTruthDetector
    from activescrew.cli import main
    from activescrew.sim import SimCell

    with SimCell(PACK) as cell:
        bar = _part_over(cell, HIDDEN)
        hidden = cell.screws[HIDDEN]
        earlier = _previous_from_truth(cell, tmp_path / "stage1.json", leave_out={HIDDEN})
        corners = cell.part_corners_base(bar)
        cell.remove_part(bar)  # the operator unscrewed its nuts and lifted it off
        lo, hi = corners.min(axis=0) - 0.03, corners.max(axis=0) + 0.03
        monkeypatch.setattr(ur, "URArm", lambda config: cell.arm)
        monkeypatch.setattr(realsense, "RealSenseCamera", lambda config=None: cell.camera)
        monkeypatch.setattr(commands, "load_detector", lambda *a, **k: (SimTruthDetector(cell), "truth double"))
        out = tmp_path / "stage2.json"
        box = ",".join(f"{v:.4f}" for v in (lo[0], lo[1], 0.0, hi[0], hi[1], hi[2]))
        code = main(["map", "--robot", "ur", "--host", "127.0.0.1", "--camera", "realsense", "--hand-eye",
                     "unused.json", "--pack-box", box, "--previous", str(tmp_path / "stage1.json"),
                     "--taken-off", "busbar B3", "--json", str(out), "--no-verifier", "--tiled-phases", "none"])
    assert code == 0
    payload = json.loads(out.read_text())
    _check_next_stage(payload, earlier, hidden)
    assert payload["stages"][1]["removed_before"] == ["busbar B3"]
    assert payload["cycle"]["motion_s"]["scan"] > 10.0  # the earlier map's motion and this stage's


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--taken-off", "busbar_0"], "--taken-off names the parts .* give --previous too"),
        (["--previous", "PREV", "--taken-off", " , "], "--taken-off ' , ': no part named"),
        (["--previous", "PREV", "--stages", "2"], "--previous maps the one stage after that map"),
        (["--previous", "NOFILE"], "--previous: .*nofile.json: no such file"),
        (["--previous", "PREV", "--taken-off", "busbar_99"],
         f"--taken-off: busbar_99: not a removable part of simulated pack {PACK} .*busbar_10"),
    ],
)
def test_bad_previous_options_are_refused_before_anything_moves(tmp_path, args, message):
    from activescrew.cli import main

    (tmp_path / "prev.json").write_text(json.dumps(good_doc()))
    args = [str(tmp_path / "prev.json") if a == "PREV" else str(tmp_path / "nofile.json") if a == "NOFILE" else a
            for a in args]
    with pytest.raises(SystemExit, match=message):
        main(["map", "--sim", "--seed", str(PACK), "--truth-detector", *args])


def test_a_previous_map_that_stopped_early_is_taken_with_a_warning(tmp_path, capsys):
    from argparse import Namespace

    from activescrew.mapping.commands import _read_previous

    doc = dict(good_doc(), stopped="ArmError: UR arm halted: protective stop")
    (tmp_path / "prev.json").write_text(json.dumps(doc))
    args = Namespace(previous=str(tmp_path / "prev.json"), taken_off=None, stages=1)
    assert _read_previous(args)["screws"] == doc["screws"]
    assert "warning: the --previous map stopped early (ArmError: UR arm halted" in capsys.readouterr().out
    assert _read_previous(Namespace(previous=None, taken_off=None, stages=1)) is None
