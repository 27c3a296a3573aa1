"""Fusion of constructed detections: duplicates merged, neighbours kept apart, class vote, weights."""

import math
from dataclasses import replace

import numpy as np
import pytest

from activescrew.geometry.camera import Intrinsics
from activescrew.geometry.transforms import invert, look_along, transform_points
from activescrew.mapping.fusion import FusedScrew, FusionConfig, Observation, ViewRecord, drop_close_duplicates, fuse

K = Intrinsics.d435(640, 480)
UP = np.array([0.0, 0.0, 1.0])


def camera_over(point, tilt_deg=0.0, standoff=0.3, azimuth_deg=0.0):
    """A camera looking at ``point`` from ``tilt_deg`` off the +z surface normal."""
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    direction = np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    return look_along(direction, point, standoff, np.array([1.0, 0.0, 0.0]))


def box_around(point, T, half_px=12.0):
    p = np.linalg.inv(T) @ np.append(point, 1.0)
    u, v = K.fx * p[0] / p[2] + K.cx + 0.5, K.fy * p[1] / p[2] + K.cy + 0.5
    return np.array([u - half_px, v - half_px, u + half_px, v + half_px])


def obs(point, view_id, cls="hex_screw", tilt=0.0, score=0.9, offset=(0.0, 0.0, 0.0), aim=None, azimuth=0.0):
    aim = np.asarray(point if aim is None else aim, dtype=float)
    T = camera_over(aim, tilt, azimuth_deg=azimuth)
    p = np.asarray(point, dtype=float) + np.asarray(offset)
    return Observation(
        position_base_m=p,
        axis_base=UP.copy(),
        class_name=cls,
        score=score,
        view_id=view_id,
        T_base_camera=T,
        plane_inliers=500,
        box_xyxy=box_around(p, T),
        intrinsics=K,
    )


def test_duplicates_from_several_views_merge_into_one_screw():
    rng = np.random.default_rng(0)
    p = np.array([0.6, 0.1, 0.12])
    observations = [obs(p, v, tilt=t, offset=rng.normal(0, 0.0005, 3)) for v, t in enumerate((0, 10, 25, 40))]
    screws = fuse(observations)
    assert len(screws) == 1
    assert screws[0].views == 4
    assert np.linalg.norm(screws[0].position_base_m - p) < 0.001


def test_near_neighbours_stay_apart():
    a, b = np.array([0.6, 0.1, 0.12]), np.array([0.6, 0.118, 0.12])  # 18 mm apart, like a tight screw row
    observations = []
    for v, t in enumerate((0, 20, 35)):
        observations += [obs(a, v, tilt=t, aim=(a + b) / 2), obs(b, v, tilt=t, aim=(a + b) / 2)]
    screws = fuse(observations)
    assert len(screws) == 2
    found = sorted(screws, key=lambda s: s.position_base_m[1])
    assert np.linalg.norm(found[0].position_base_m - a) < 1e-3
    assert np.linalg.norm(found[1].position_base_m - b) < 1e-3
    assert all(s.views == 3 for s in screws)


def test_two_detections_in_one_view_are_two_screws_unless_their_heads_would_overlap():
    a = np.array([0.6, 0.1, 0.12])
    # association alone (the final duplicate rule off): one view never sees a screw twice 8 mm apart
    cfg = FusionConfig(associate_radius_m=0.05, final_duplicate_radius_m=0.0)
    screws = fuse([obs(a, 0), obs(a + [0.008, 0, 0], 0, aim=a)], cfg)
    assert len(screws) == 2


def test_final_map_keeps_one_of_two_same_class_screws_closer_than_the_association_radius():
    # a network's two boxes 6 mm apart on one nut in every view (head and washer, say) make two groups:
    # one view never sees a screw twice, and 6 mm is more than the same-view duplicate radius
    a = np.array([0.6, 0.1, 0.12])
    observations = []
    for v, t in enumerate((0, 15, 30)):
        observations += [obs(a, v, cls="hex_nut", tilt=t, score=0.9),
                         obs(a + [0.006, 0, 0], v, cls="hex_nut", tilt=t, score=0.7, aim=a)]
    split = fuse(observations, FusionConfig(final_duplicate_radius_m=0.0))
    assert len(split) == 2
    screws = fuse(observations)
    assert len(screws) == 1 and screws[0].confidence == max(s.confidence for s in split)
    assert np.linalg.norm(screws[0].position_base_m - a) < 1e-3  # equally certain: the more confident stays
    # another class that close, or the same class 12 mm away, is another screw
    other = [o if i % 2 == 0 else obs(a + [0.006, 0, 0], o.view_id, cls="hex_screw", tilt=(0, 15, 30)[i // 2],
                                       score=0.7, aim=a) for i, o in enumerate(observations)]
    assert len(fuse(other)) == 2
    far = [o if i % 2 == 0 else obs(a + [0.012, 0, 0], o.view_id, cls="hex_nut", tilt=(0, 15, 30)[i // 2],
                                     score=0.7, aim=a) for i, o in enumerate(observations)]
    assert len(fuse(far)) == 2
    with pytest.raises(ValueError, match="final_duplicate_radius_m"):
        FusionConfig(final_duplicate_radius_m=-0.001)


def test_of_two_close_duplicates_the_more_certain_position_stays_whatever_the_confidence():
    def screw(x_m: float, confidence: float, sigma_m: float, cls: str = "hex_nut") -> FusedScrew:
        return FusedScrew(position_base_m=np.array([x_m, 0.0, 0.1]), axis_base=UP.copy(), class_name=cls,
                          confidence=confidence, views=2, sigma_m=sigma_m, best_view_angle_deg=0.0, aligned=True)

    aligned, confident, apart, other = (screw(0.5, 0.7, 0.0005), screw(0.507, 0.95, 0.004), screw(0.52, 0.9, 0.004),
                                        screw(0.503, 0.9, 0.004, "hex_screw"))
    kept = drop_close_duplicates([confident, apart, aligned, other], 0.010)
    assert kept == [apart, aligned, other]  # order kept; 13 mm away and another class stay
    tie = screw(0.507, 0.95, 0.0005)
    assert drop_close_duplicates([aligned, tie], 0.010) == [tie]  # equal certainty: the more confident
    assert drop_close_duplicates([confident, aligned], 0.0) == [confident, aligned]


def test_duplicate_boxes_of_one_view_merge_also_across_classes():
    # a network's two boxes on one head (one per class survives class-aware NMS), in every view
    p = np.array([0.6, 0.1, 0.12])
    observations = []
    for v, t in enumerate((0, 15, 30)):
        observations += [
            obs(p, v, tilt=t, score=0.9),
            obs(p, v, cls="hex_nut", tilt=t, score=0.4, offset=(0.0015, 0.0, 0.0)),
        ]
    screws = fuse(observations)
    assert len(screws) == 1 and screws[0].class_name == "hex_screw"
    assert screws[0].views == 3
    strict = fuse(observations, FusionConfig(same_view_duplicate_radius_m=0.0))
    assert len(strict) == 2  # without the rule, the duplicates of each view split into two screws


def test_class_is_voted_and_confidence_reflects_disagreement():
    p = np.array([0.5, -0.1, 0.1])
    observations = [obs(p, v, tilt=t) for v, t in enumerate((0.5, 5, 10))] + [
        obs(p, 3, cls="hex_nut", tilt=5)
    ]
    screws = fuse(observations)
    assert len(screws) == 1
    assert screws[0].class_name == "hex_screw"
    unanimous = fuse([obs(p, v, tilt=t) for v, t in enumerate((0.5, 5, 10))])[0]
    assert screws[0].confidence < unanimous.confidence


def test_aligned_views_weigh_more_and_give_the_axis():
    p = np.array([0.5, 0.0, 0.1])
    aligned = obs(p, 0, tilt=0.5)
    tilted_axis = np.array([0.0, np.sin(0.05), np.cos(0.05)])
    oblique = Observation(
        position_base_m=p + [0.004, 0, 0],
        axis_base=tilted_axis,
        class_name="hex_screw",
        score=0.9,
        view_id=1,
        T_base_camera=camera_over(p, 45),
        intrinsics=K,
        box_xyxy=box_around(p, camera_over(p, 45)),
    )
    screw = fuse([oblique, aligned])[0]
    assert np.linalg.norm(screw.position_base_m - p) < 0.0005  # the 4 mm oblique error barely moves it
    assert np.allclose(screw.axis_base, UP)
    assert screw.aligned and not screw.needs_revisit


def test_screw_seen_once_obliquely_is_kept_and_flagged_for_revisit():
    p = np.array([0.5, 0.0, 0.1])
    screws = fuse([obs(p, 0, tilt=40)])
    assert len(screws) == 1
    assert screws[0].needs_revisit


def test_oblique_box_centre_error_folds_into_the_aligned_screw():
    """A 12 mm oblique error exceeds the association radius, but the aligned estimate lies in its box."""
    p = np.array([0.5, 0.0, 0.1])
    T = camera_over(p, 40)
    off = p + np.array([0.012, 0.0, 0.0])
    oblique = Observation(
        position_base_m=off,
        axis_base=UP,
        class_name="hex_screw",
        score=0.9,
        view_id=2,
        T_base_camera=T,
        box_xyxy=box_around(p, T, 20.0),
        intrinsics=K,
    )
    screws = fuse([obs(p, 0), obs(p, 1, tilt=2), oblique])
    assert len(screws) == 1
    assert screws[0].views == 3


def views_measuring(p, nearer_m):
    """Five views from above of point p whose depth everywhere reads ``nearer_m`` (m) in front of p."""
    views = []
    for v in (1, 2, 3, 4, 5):
        T = camera_over(p, 4 * v)
        z = float(transform_points(invert(T), p)[2])
        views.append(ViewRecord(v, T, K, np.full((480, 640), z - nearer_m, np.float32)))
    return views


def test_views_that_should_have_seen_a_detection_lower_its_confidence():
    p = np.array([0.5, 0.0, 0.1])
    ghost = obs(p, 0, tilt=10)
    assert len(fuse([ghost], views=views_measuring(p, 0.0))) == 0  # the surface is where the screw would be
    # something was in front of it: no evidence against it
    assert len(fuse([ghost], views=views_measuring(p, 0.1))) == 1


def test_a_bar_a_few_millimetres_above_the_head_is_no_evidence_against_it():
    """A busbar 8-11 mm above a module cover hides the cover screws under it from above."""
    p = np.array([0.5, 0.0, 0.1])
    ghost = obs(p, 0, tilt=10)
    bar = views_measuring(p, 0.007)
    assert len(fuse([ghost], views=bar)) == 1
    assert fuse([ghost], FusionConfig(miss_occlusion_m=0.010), views=bar) == []  # the tolerance until this version


def test_the_occlusion_tolerance_shrinks_with_an_uncertain_position():
    """A part 3 mm in front of a precise position is the surface it lies on (a miss); in front of a position
    seen only from 45 deg (sigma 1.8 mm, tolerance 5 - 2 x 1.8 mm) it is a part above the head."""
    p = np.array([0.5, 0.0, 0.1])
    near = views_measuring(p, 0.003)
    precise, uncertain = obs(p, 0, tilt=10), obs(p, 0, tilt=45)
    assert fuse([precise], views=near) == []
    kept = fuse([uncertain], views=near)
    assert len(kept) == 1 and kept[0].misses == 0 and 0.0015 < kept[0].sigma_m < 0.002
    assert fuse([uncertain], FusionConfig(miss_occlusion_sigma_gain=0.0), views=near) == []  # before this version
    assert fuse([uncertain], FusionConfig(miss_occlusion_min_m=0.004), views=near) == []  # the floor holds
    with pytest.raises(ValueError, match="miss_occlusion_min_m"):
        FusionConfig(miss_occlusion_min_m=0.006)
    with pytest.raises(ValueError, match="miss_occlusion_sigma_gain"):
        FusionConfig(miss_occlusion_sigma_gain=-1.0)


def test_a_head_placed_on_the_bar_over_it_moves_to_where_a_steep_view_saw_it():
    """From above, the box of a head under a busbar reads the bar's depth and places the head on the bar,
    7 mm up, where five other views see the bar and no head: dropped for its misses (scoring 0.8, too low
    to exempt it from them). A view from the side that looked under the bar placed it right; the map takes
    that position."""
    p = np.array([0.5, 0.0, 0.1])
    on_bar = obs(p, 0, tilt=2, score=0.8, offset=(0.0, 0.0, 0.007))
    bar = views_measuring(p, 0.007)  # the bar's top is 7 mm above the head, where on_bar lies
    assert fuse([on_bar], views=bar) == []
    for side in (obs(p, 9, tilt=60, offset=(0.001, 0.0, 0.0)), obs(p, 9, tilt=40, offset=(0.001, 0.0, 0.0))):
        screws = fuse([on_bar, side], views=bar)
        assert len(screws) == 1 and screws[0].views == 2 and screws[0].misses == 0
        assert np.linalg.norm(screws[0].position_base_m - p) < 0.0015
        assert screws[0].confidence >= FusionConfig().min_confidence
        # placed by the side view, so it counts as seen from there: not aligned, to be revisited
        assert screws[0].best_view_angle_deg == pytest.approx(side.view_angle_deg) and screws[0].needs_revisit
        assert fuse([on_bar, side], FusionConfig(relocate_missed=False), views=bar) == []
    # a side view of something 12 mm away is another matter, and so is one of the other class
    assert fuse([on_bar, obs(p, 9, tilt=60, offset=(0.0, 0.012, 0.007))], views=bar) == []
    assert fuse([on_bar, obs(p, 9, cls="hex_nut", tilt=60, offset=(0.001, 0.0, 0.0))], views=bar) == []
    # where the other views see the surface at the side view's position too, nothing is rescued
    surface = views_measuring(p, 0.0) + views_measuring(p + [0.0, 0.0, 0.007], 0.0)
    surface = [replace(v, view_id=v.view_id + 10 * (i // 5)) for i, v in enumerate(surface)]
    assert fuse([on_bar, obs(p, 9, tilt=60, offset=(0.001, 0.0, 0.0))], views=surface) == []


def test_misses_do_not_remove_a_screw_seen_twice_and_once_clearly_near_its_axis():
    """A network misses well-visible heads in some top views; two views, one near the axis with a sure
    whole box, outweigh that."""
    p = np.array([0.5, 0.0, 0.1])
    surface = views_measuring(p, 0.0)  # five views from above that show the surface where the head would be
    off = FusionConfig(miss_exempt_min_views=0)

    def kept(*sightings, config=None):
        return len(fuse(list(sightings), config, views=surface))

    clear, side = obs(p, 0, tilt=10, score=0.95), obs(p, 6, tilt=40, score=0.9)
    assert kept(clear, side, config=off) == 0  # five misses against two views
    assert kept(clear, side) == 1
    screw = fuse([clear, side], views=surface)[0]
    assert screw.misses == 5 and screw.confidence > 0.9  # the misses are kept, not counted
    assert kept(clear) == 0  # one view is not enough
    assert kept(replace(clear, score=0.8), side) == 0  # not sure enough
    assert kept(replace(clear, truncated=True), side) == 0  # a box cut by the border
    assert kept(obs(p, 0, tilt=30, score=0.95), side) == 0  # not near the axis
    assert kept(clear, side, config=FusionConfig(miss_exempt_max_angle_deg=5.0)) == 0


@pytest.mark.parametrize(
    ("field", "value"),
    [("miss_exempt_min_views", -1), ("miss_exempt_max_angle_deg", 0.0), ("miss_exempt_min_score", 1.0)],
)
def test_miss_exemption_options_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        FusionConfig(**{field: value})


def test_a_neighbours_detection_does_not_excuse_a_miss():
    p = np.array([0.5, 0.0, 0.1])
    views = [ViewRecord(v, camera_over(p, 4 * v), K, np.full((480, 640), 0.3, np.float32)) for v in (1, 2, 3, 4, 5)]

    def seen_with(other_m, config=None):
        # the ghost in view 0, and in every other view one detection other_m (m) away from it
        others = [obs(p + [other_m, 0.0, 0.0], v.view_id, aim=p) for v in views]
        return [s for s in fuse([obs(p, 0, tilt=10), *others], config, views=views) if s.views == 1]

    assert seen_with(0.018) == []  # a neighbour 18 mm away (screws stand >= 21 mm apart): still misses
    assert len(seen_with(0.018, FusionConfig(miss_radius_m=0.025))) == 1  # the 25 mm radius excused them


def test_a_detection_kept_out_of_the_map_still_excuses_its_view_of_a_miss():
    p = np.array([0.5, 0.0, 0.1])
    surface = views_measuring(p, 0.0)  # five views from above showing the surface where the head would be
    off = FusionConfig(miss_exempt_min_views=0)
    sightings = [obs(p, 0, tilt=10, score=0.95), obs(p, 6, tilt=40, score=0.9)]
    assert fuse(sightings, off, views=surface) == []  # five misses against two views
    excused = [(v.view_id, p + [0.002, 0.0, 0.0]) for v in surface]
    kept = fuse(sightings, off, views=surface, excused=excused)
    assert len(kept) == 1 and kept[0].misses == 0 and kept[0].views == 2  # excused, not counted as views
    assert np.allclose(kept[0].position_base_m, p)
    far = [(v.view_id, p + [0.05, 0.0, 0.0]) for v in surface]  # detections elsewhere excuse nothing
    assert fuse(sightings, off, views=surface, excused=far) == []


def unreliable(point, view_id, tilt):
    return Observation(**{**obs(point, view_id, tilt=tilt).__dict__, "truncated": True})


def test_single_unreliable_sighting_is_dropped_only_when_asked():
    cut = unreliable(np.array([0.5, 0.0, 0.1]), 0, tilt=10)
    assert fuse([cut]) == []
    kept = fuse([cut], FusionConfig(min_views_all_unreliable=1))
    assert len(kept) == 1 and kept[0].needs_revisit


def test_screws_seen_only_through_unreliable_boxes_need_enough_views():
    p = np.array([0.5, 0.0, 0.1])
    two = [unreliable(p, 0, 0.0), unreliable(p, 1, 5.0)]
    assert fuse(two) == []  # default: 3 views
    assert len(fuse(two, FusionConfig(min_views_all_unreliable=2))) == 1
    three = two + [unreliable(p, 2, 10.0)]
    assert len(fuse(three)) == 1
    # one reliable box among them is enough
    assert len(fuse([two[0], obs(p, 1, tilt=5.0)])) == 1
    with pytest.raises(ValueError, match="min_views_all_unreliable"):
        FusionConfig(min_views_all_unreliable=0)


def test_screws_seen_only_through_unreliable_boxes_go_when_views_missed_them():
    """Three cut boxes and two views that show the surface where the head would be: confident enough
    (0.67), but on the development maps every such screw with two or more misses was a wrong entry."""
    p = np.array([0.5, 0.0, 0.1])
    three = [unreliable(p, 0, 0.0), unreliable(p, 6, 5.0), unreliable(p, 7, 10.0)]
    surface = views_measuring(p, 0.0)
    assert fuse(three, views=surface[:2]) == []
    kept = fuse(three, FusionConfig(all_unreliable_max_misses=2), views=surface[:2])
    assert len(kept) == 1 and kept[0].misses == 2 and kept[0].confidence > FusionConfig().min_confidence
    assert len(fuse(three, views=surface[:1])) == 1  # one miss is allowed
    assert len(fuse([*three[:2], obs(p, 7, tilt=10.0)], views=surface[:2])) == 1  # one whole box: the rule is off
    with pytest.raises(ValueError, match="all_unreliable_max_misses"):
        FusionConfig(all_unreliable_max_misses=-1)


def test_oblique_box_centre_is_taken_at_mid_height_of_the_head():
    from types import SimpleNamespace

    from activescrew.mapping.scan import oblique_top_centre

    n = np.array([0.0, -np.sin(0.7), -np.cos(0.7)])  # surface tilted 40 deg, normal toward the camera
    p0 = np.array([0.02, 0.05, 0.40])  # foot of the screw axis on the surface, camera frame
    h = 0.007
    mid = p0 + n * h / 2
    u, v = K.fx * mid[0] / mid[2] + K.cx + 0.5, K.fy * mid[1] / mid[2] + K.cy + 0.5
    box = np.array([u - 9, v - 7, u + 9, v + 7])
    fit = SimpleNamespace(
        plane=SimpleNamespace(normal=n, offset_m=float(n @ p0)), head_height_m=h, top_centre_m=np.zeros(3)
    )
    assert np.linalg.norm(oblique_top_centre(fit, box, K, 0.5) - (p0 + n * h)) < 1e-6
    # fit_screw's own rule (the ray meets the raised plane) lands off the axis by h/2 * tan(40 deg)
    assert np.linalg.norm(oblique_top_centre(fit, box, K, 1.0) - (p0 + n * h)) > 0.002


def test_weak_screws_are_dropped_from_the_final_map_only():
    p = np.array([0.6, 0.1, 0.12])
    weak = [obs(p, 0, score=0.45)]  # one untruncated view: confidence 0.45
    assert fuse(weak) == []  # the final map's threshold is 0.5
    scanning = FusionConfig(min_confidence=FusionConfig().scan_min_confidence)
    kept = fuse(weak, scanning)
    assert len(kept) == 1 and kept[0].confidence == pytest.approx(0.45)
    with pytest.raises(ValueError, match="scan_min_confidence"):
        FusionConfig(scan_min_confidence=1.0)


def test_many_weak_oblique_detections_do_not_make_a_screw_but_an_aligned_view_does():
    p = np.array([0.6, 0.1, 0.12])
    weak_oblique = [obs(p, v, tilt=t, score=0.4, azimuth=a) for v, (t, a) in enumerate(((40, 0), (45, 90)))]
    # two views at 0.4 give a noisy-OR confidence of 0.64, above min_confidence
    screws = fuse(weak_oblique, FusionConfig(weak_mean_score=0.0))
    assert len(screws) == 1 and screws[0].confidence > 0.6 and screws[0].sigma_m > 0.001
    assert fuse(weak_oblique) == []
    # the same weak scores with an aligned view: the position is certain, so the screw stays
    with_aligned = weak_oblique + [obs(p, 9, tilt=0.0, score=0.4)]
    kept = fuse(with_aligned)
    assert len(kept) == 1 and kept[0].sigma_m <= 0.001
    # and strong oblique detections stay as they were
    assert len(fuse([obs(p, v, tilt=t, score=0.8, azimuth=a) for v, (t, a) in enumerate(((40, 0), (45, 90)))])) == 1
    with pytest.raises(ValueError, match="weak_max_sigma_m"):
        FusionConfig(weak_max_sigma_m=0.0)


def test_a_screw_seen_only_steeply_is_mapped_from_those_views_alone():
    cfg = FusionConfig()
    p, q = np.array([0.5, 0.0, 0.1]), np.array([0.5, 0.06, 0.1])
    steep = obs(p, 0, tilt=60)  # beyond max_view_angle_deg, within steep_only_max_view_angle_deg
    assert cfg.max_view_angle_deg < steep.view_angle_deg < cfg.steep_only_max_view_angle_deg
    screws = fuse([steep, obs(q, 1), obs(q, 2, tilt=20)])
    assert len(screws) == 2
    lone = next(s for s in screws if np.linalg.norm(s.position_base_m - p) < 1e-9)
    assert lone.views == 1 and lone.needs_revisit
    # turned off, or steeper than the limit: only the other screw
    assert len(fuse([steep, obs(q, 1)], FusionConfig(steep_only_max_view_angle_deg=cfg.max_view_angle_deg))) == 1
    assert len(fuse([obs(p, 0, tilt=75), obs(q, 1)])) == 1
    # 68 deg: within the default 70 deg (a busbar nut seen whole only from there), past the earlier 66
    assert len(fuse([obs(p, 0, tilt=68), obs(q, 1)])) == 2
    assert len(fuse([obs(p, 0, tilt=68), obs(q, 1)], FusionConfig(steep_only_max_view_angle_deg=66.0))) == 1


def test_a_head_cut_off_from_above_and_whole_from_the_side_is_mapped_from_the_side():
    """Under a busbar's edge: the views from above see part of the head (unreliable boxes, too few to
    map), a steep view beside the bar sees all of it."""
    p = np.array([0.5, 0.0, 0.1])
    from_above = [unreliable(p + [0.004, 0.0, 0.0], 0, 0.0), unreliable(p + [0.004, 0.0, 0.0], 1, 20.0)]
    assert fuse(from_above) == []
    side = obs(p, 2, tilt=60, offset=(0.001, 0.0, 0.0))
    screws = fuse([*from_above, side])
    assert len(screws) == 1 and screws[0].needs_revisit
    assert np.linalg.norm(screws[0].position_base_m - p) < 0.002  # the reliable side view decides
    # a side view as unreliable as the others adds nothing
    assert fuse([*from_above, unreliable(p, 2, 60.0)]) == []
    # and one reliable view from above maps it the ordinary way, without the side view's help
    assert len(fuse([from_above[0], obs(p, 1, tilt=20.0), side])) == 1


def test_a_steep_sighting_of_a_mapped_screw_adds_no_second_entry():
    p = np.array([0.5, 0.0, 0.1])
    regular = [obs(p, 0), obs(p, 1, tilt=30)]
    # the other class 8 mm off: its own group, but within the association radius of the mapped screw
    screws = fuse(regular + [obs(p, 2, cls="hex_nut", tilt=60, offset=(0.008, 0.0, 0.0))])
    assert [(s.class_name, s.views) for s in screws] == [("hex_screw", 2)]
    # 25 mm off it is another screw
    screws = fuse(regular + [obs(p, 2, cls="hex_nut", tilt=60, offset=(0.025, 0.0, 0.0))])
    assert sorted(s.class_name for s in screws) == ["hex_nut", "hex_screw"]
    with pytest.raises(ValueError, match="steep_only_max_view_angle_deg"):
        FusionConfig(steep_only_max_view_angle_deg=40.0)


def test_a_box_that_takes_in_something_above_the_head_weighs_little():
    p = np.array([0.5, 0.0, 0.1])
    # a close aligned view whose box takes in a cable: raised part 12 mm, centre 4.5 mm off
    aligned = replace(obs(p, 0, offset=(0.0045, 0.0, 0.0)), head_height_m=0.012)
    oblique = [replace(obs(p, v, tilt=40.0, azimuth=90.0 * v), head_height_m=0.004) for v in (1, 2, 3)]
    # the median rule alone: 12 mm is too tall for a screw as well, and those rules are off here
    median_rule = FusionConfig(too_tall_screw_factor=1.0, screw_entry_max_head_height_m=math.inf)
    screw = fuse([aligned, *oblique], median_rule)[0]
    assert np.linalg.norm(screw.position_base_m - p) < 0.002
    off = FusionConfig(tall_head_factor=1.0, too_tall_screw_factor=1.0, screw_entry_max_head_height_m=math.inf)
    unweighted = fuse([aligned, *oblique], off)[0]
    assert np.linalg.norm(unweighted.position_base_m - p) > 0.003
    # the same heights everywhere, or a single known height, change nothing
    for height in (0.012, None):
        group = [aligned, *(replace(o, head_height_m=height) for o in oblique)]
        assert np.allclose(fuse(group, median_rule)[0].position_base_m, fuse(group, off)[0].position_base_m)


def test_a_screw_box_taller_than_a_screw_can_be_weighs_little_even_when_most_boxes_are():
    p = np.array([0.5, 0.0, 0.1])
    # three views from above take in the busbar over the head (raised part 10 mm, centre 4.5 mm off): they
    # are the median, so only the class's height limit (screw_max_head_height_m, 9 mm) speaks against them
    above = [replace(obs(p, v, tilt=5.0 * v, offset=(0.0045, 0.0, 0.0)), head_height_m=0.010) for v in (0, 1, 2)]
    side = [replace(obs(p, v, tilt=20.0, azimuth=90.0 * v), head_height_m=0.004) for v in (3, 4)]
    error_mm = {
        factor: 1000
        * np.linalg.norm(fuse([*above, *side], FusionConfig(too_tall_screw_factor=factor))[0].position_base_m - p)
        for factor in (0.1, 1.0)
    }
    assert error_mm[0.1] < 2.5 < 3.5 < error_mm[1.0]
    # a nut may stand that tall, and a steep view's raised part is not trusted for the rule
    nuts = [replace(o, class_name="hex_nut") for o in [*above, *side]]
    steep = [replace(obs(p, v, tilt=30.0 + 5.0 * v, offset=(0.0045, 0.0, 0.0)), head_height_m=0.010) for v in (0, 1, 2)]
    for group in (nuts, [*steep, *side]):
        assert np.allclose(
            fuse(group)[0].position_base_m, fuse(group, FusionConfig(too_tall_screw_factor=1.0))[0].position_base_m
        )
    with pytest.raises(ValueError, match="too_tall_screw_factor"):
        FusionConfig(too_tall_screw_factor=-0.1)


def test_a_nut_box_lower_than_a_nut_can_be_weighs_little():
    p = np.array([0.5, 0.0, 0.1])
    # a look-past box fitted a plane facing the camera: it reads 2.6 mm, seems aligned, and is 6 mm off
    low = replace(obs(p, 0, cls="hex_nut", offset=(0.006, 0.0, 0.0)), head_height_m=0.0026)
    others = [replace(obs(p, v, cls="hex_nut", tilt=15.0 + 10.0 * v, azimuth=90.0 * v), head_height_m=0.008)
              for v in (1, 2)]
    error_mm = {
        factor: 1000
        * np.linalg.norm(fuse([low, *others], FusionConfig(too_low_nut_factor=factor))[0].position_base_m - p)
        for factor in (0.1, 1.0)
    }
    assert error_mm[0.1] < 2.0 < 4.0 < error_mm[1.0]
    # a screw head may stand that low, and a steep view's raised part is not trusted for the rule
    screws = [replace(o, class_name="hex_screw") for o in [low, *others]]
    steep = replace(obs(p, 0, cls="hex_nut", tilt=35.0, offset=(0.006, 0.0, 0.0)), head_height_m=0.0026)
    for group in (screws, [steep, *others]):
        assert np.allclose(
            fuse(group)[0].position_base_m, fuse(group, FusionConfig(too_low_nut_factor=1.0))[0].position_base_m
        )
    with pytest.raises(ValueError, match="too_low_nut_factor"):
        FusionConfig(too_low_nut_factor=1.5)


def test_a_screw_that_every_box_reads_taller_than_a_screw_can_be_is_dropped():
    p = np.array([0.5, 0.0, 0.1])
    # a busbar's edge seen as a screw head in two oblique views, its raised part 11-13 mm: no screw stands so tall
    tall = [replace(obs(p, v, tilt=30.0 + 10.0 * v, azimuth=90.0 * v), head_height_m=0.011 + 0.002 * v) for v in (0, 1)]
    assert fuse(tall) == []
    assert len(fuse(tall, FusionConfig(screw_entry_max_head_height_m=math.inf))) == 1
    assert len(fuse(tall, FusionConfig(screw_entry_max_head_height_m=0.014))) == 1
    # one box that reads like a screw head keeps it; a box with no depth on its raised part tells nothing
    third = replace(obs(p, 2, tilt=45.0, azimuth=180.0), head_height_m=0.006)
    assert len(fuse([*tall, third])) == 1
    assert fuse([*tall, replace(third, head_height_m=None)]) == []
    assert len(fuse([replace(o, head_height_m=None) for o in tall])) == 1
    # a nut on its stud stands that tall
    nuts = fuse([replace(o, class_name="hex_nut") for o in tall])
    assert [s.class_name for s in nuts] == ["hex_nut"]
    with pytest.raises(ValueError, match="screw_entry_max_head_height_m"):
        FusionConfig(screw_entry_max_head_height_m=0.008)


@pytest.mark.parametrize("field, value", [("tall_head_excess_m", 0.0), ("tall_head_factor", 1.5)])
def test_tall_head_options_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        FusionConfig(**{field: value})


def test_head_height_speaks_against_a_class_the_box_cannot_have():
    p = np.array([0.5, 0.1, 0.1])
    # a screw head 3 mm proud: the network calls it a nut more confidently in two close views
    nut_votes = [
        replace(obs(p, v, cls="hex_nut", tilt=t, score=0.8), head_height_m=0.003) for v, t in ((0, 1.0), (1, 5.0))
    ]
    screw_votes = [replace(obs(p, v, tilt=t, score=0.5), head_height_m=0.003) for v, t in ((2, 2.0), (3, 8.0))]
    # (the nut boxes' lower position weight, too_low_nut_factor, lowers their votes as well)
    assert fuse(nut_votes + screw_votes, FusionConfig(head_class_factor=1.0, too_low_nut_factor=1.0))[0].class_name == (
        "hex_nut"
    )
    assert fuse(nut_votes + screw_votes, FusionConfig(head_class_factor=1.0))[0].class_name == "hex_screw"
    assert fuse(nut_votes + screw_votes)[0].class_name == "hex_screw"
    # a nut on its stud, 10 mm proud, called a screw: the same the other way round
    tall = [replace(o, class_name="hex_screw", head_height_m=0.010) for o in nut_votes] + [
        replace(o, class_name="hex_nut", head_height_m=0.010) for o in screw_votes
    ]
    # (the screw boxes' lower position weight, too_tall_screw_factor, lowers their votes as well)
    assert fuse(tall, FusionConfig(head_class_factor=1.0, too_tall_screw_factor=1.0))[0].class_name == "hex_screw"
    assert fuse(tall, FusionConfig(too_tall_screw_factor=1.0))[0].class_name == "hex_nut"
    assert fuse(tall)[0].class_name == "hex_nut"
    # heights that fit both classes, unknown heights and steep views leave the vote to the scores
    for height in (0.007, None):
        group = [replace(o, head_height_m=height) for o in nut_votes + screw_votes]
        assert fuse(group)[0].class_name == "hex_nut"
    steep = [replace(obs(p, v + 4, cls="hex_nut", tilt=35.0, azimuth=90.0 * v, score=0.8), head_height_m=0.003)
             for v in range(2)]
    steep_screws = [replace(obs(p, v + 6, tilt=35.0, azimuth=90.0 * v + 45.0, score=0.5), head_height_m=0.003)
                    for v in range(2)]
    assert fuse(steep + steep_screws)[0].class_name == "hex_nut"


@pytest.mark.parametrize(
    "kwargs", [{"head_class_factor": -0.1}, {"head_class_factor": 1.5}, {"nut_min_head_height_m": 0.01}]
)
def test_head_class_options_are_checked(kwargs):
    with pytest.raises(ValueError, match="head"):
        FusionConfig(**kwargs)


def test_the_miss_screen_keeps_every_view_that_sees_the_point():
    """Negative evidence screens the views with one stacked projection; it may keep too many, never too few."""
    from activescrew.mapping.fusion import _ViewGeometry

    rng = np.random.default_rng(3)
    views = [
        ViewRecord(i, camera_over(rng.uniform(-0.2, 0.2, 3) * [1, 1, 0], rng.uniform(0, 60), rng.uniform(0.12, 1.6),
                                  rng.uniform(0, 360)), K, np.zeros((2, 2), np.float32))
        for i in range(40)
    ]
    geometry = _ViewGeometry(views)
    margin = FusionConfig().miss_margin
    kept_somewhere = 0
    for point in rng.uniform(-0.3, 0.3, (300, 3)) * [1, 1, 0.2]:
        screened = set(geometry.maybe_in_view(point, margin))
        for i, view in enumerate(views):
            p = transform_points(invert(view.T_base_camera), point)
            u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
            inside = 0.15 < p[2] < 1.5 and margin * K.width <= u <= K.width - 1 - margin * K.width and (
                margin * K.height <= v <= K.height - 1 - margin * K.height
            )
            if inside:
                assert i in screened
                kept_somewhere += 1
    assert kept_somewhere > 100  # the scene does put points inside many views


def test_view_angle_and_depth_are_those_of_the_pose():
    o = obs([0.1, 0.0, 0.0], 1, tilt=30.0)
    assert o.view_angle_deg == pytest.approx(30.0, abs=1e-9)
    assert o.depth_m == pytest.approx(0.3, abs=1e-9)


def test_the_final_map_takes_the_verifiers_class_and_probability_and_drops_what_it_rejects():
    from activescrew.mapping.fusion import verified_observations

    p, q, r = np.array([0.6, 0.1, 0.12]), np.array([0.7, 0.1, 0.12]), np.array([0.8, 0.1, 0.12])
    weak_real = replace(obs(p, 0, score=0.4), verified=("hex_screw", 0.95))  # a head the detector scored low
    phantom = replace(obs(q, 0, score=0.9), verified=("hex_screw", 0.1))  # the detector sure, the verifier not
    nut = replace(obs(r, 0, score=0.8), verified=("hex_nut", 0.9))  # another class
    unchecked = obs(r + [0.05, 0, 0], 0, score=0.8)  # no verifier (the truth double): as it is
    observations = [weak_real, phantom, nut, unchecked]
    checked = verified_observations(observations, 0.5)
    assert [(o.class_name, o.score) for o in checked] == [("hex_screw", 0.95), ("hex_nut", 0.9), ("hex_screw", 0.8)]
    final = fuse(observations)
    assert sorted((round(float(s.position_base_m[0]), 2), s.class_name) for s in final) == [
        (0.6, "hex_screw"), (0.8, "hex_nut"), (0.85, "hex_screw")
    ]
    # off: the detector's own classes and scores (the weak head drops below 0.5, the phantom stays)
    own = fuse(observations, FusionConfig(use_verifier=False))
    assert sorted((round(float(s.position_base_m[0]), 2), s.class_name) for s in own) == [
        (0.7, "hex_screw"), (0.8, "hex_screw"), (0.85, "hex_screw")
    ]
    with pytest.raises(ValueError, match="verified_min_score"):
        FusionConfig(verified_min_score=1.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"aligned_angle_deg": -1.0},
        {"aligned_angle_deg": 100.0},
        {"head_class_max_angle_deg": 120.0},
        {"miss_max_angle_deg": -3.0},
        {"miss_max_angle_deg": 95.0},
        {"miss_radius_m": -0.015},
        {"miss_margin": 0.6},
        {"miss_margin": -0.05},
        {"depth_noise_per_m": -0.004},
        {"sigma_floor_m": -0.0003},
        {"sigma_floor_m": 0.0, "depth_noise_per_m": 0.0},  # a zero sigma: an infinite weight
        {"oblique_gain": -3.0},
        {"truncated_factor": 0.0},
        {"size_power": -4.0},
    ],
)
def test_nonsense_angles_radii_and_noise_are_refused(kwargs):
    with pytest.raises(ValueError, match="FusionConfig"):
        FusionConfig(**kwargs)
