"""The whole-pack map end to end in the MuJoCo cell, with the detector double reading the truth."""

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from activescrew.cli import main  # noqa: E402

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
        assert set(s) == {"id", "class", "position_base_m", "axis_base", "confidence", "views", "order"}
        assert s["class"] in ("hex_screw", "hex_nut")
        assert abs(np.linalg.norm(s["axis_base"]) - 1) < 1e-4
        assert 0 < s["confidence"] <= 1 and s["views"] >= 1
    assert sorted(s["order"] for s in screws) == list(range(len(screws)))
    assert {"total_s", "per_screw_s", "motion_s", "perception_s"} <= set(doc["cycle"])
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


def test_look_past_views_are_taken_where_cables_hide_a_surface(tmp_path):
    out = tmp_path / "map.json"
    # pack 10001: parts of its surfaces are hidden behind other parts in every planned view
    code = main(["map", "--sim", "--seed", "10001", "--truth-detector", "--look-past-views", "2",
                 "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert 1 <= doc["cycle"]["look_past_views"] <= 2
    assert doc["cycle"]["motion_s"]["look_past"] > 0
    assert doc["truth"]["recall"] >= 0.9 and doc["truth"]["precision"] >= 0.9
    assert sorted(s["order"] for s in doc["screws"]) == list(range(len(doc["screws"])))


def test_negative_look_past_views_is_refused():
    with pytest.raises(SystemExit, match="look-past-views"):
        main(["map", "--sim", "--truth-detector", "--look-past-views", "-1"])
