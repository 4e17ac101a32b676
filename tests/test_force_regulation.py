"""benchmarks/force_regulation: the marker-shift and resolution measures on the real gel renderer, the
masking rule's token keep ratio, the reaction-time and pooled-policy arithmetic, and one real demo."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks" / "force_regulation"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import analysis  # noqa: E402
import demos  # noqa: E402

from lerobot_caat.envs.constants import G  # noqa: E402
from lerobot_caat.envs.tactile_env import GelSightRenderer  # noqa: E402

SIDE = 64
PX_PER_N = 0.03 * SIDE  # the renderer's marker shift per newton of shear


def pressed(depth_m: float = 0.001) -> np.ndarray:
    """A pad pressed evenly (deep enough that every marker moves with the full shear)."""
    return np.full((SIDE // 2, SIDE // 2), depth_m)


def test_marker_centroids_measure_a_one_pixel_shift():
    gel = GelSightRenderer(SIDE, SIDE)
    a, b, bare = demos.shear_only_images(gel, pressed(), np.array([0.0, 1.0 / PX_PER_N]))
    shift = demos.marker_centroids(a, bare, gel.markers, 4) - demos.marker_centroids(b, bare, gel.markers, 4)
    # every marker moves one whole pixel down; the uint8 images leave the centroid within 0.01 px of it
    np.testing.assert_allclose(shift[:, 1], 1.0, atol=0.01)
    np.testing.assert_allclose(shift[:, 0], 0.0, atol=0.01)


def test_shear_only_images_are_equal_off_contact():
    gel = GelSightRenderer(SIDE, SIDE)
    a, b, _ = demos.shear_only_images(gel, np.zeros((SIDE // 2, SIDE // 2)), np.array([0.0, 3.0]))
    assert np.array_equal(a, b)  # markers move with the gel only where it is pressed


def test_shear_resolution_is_the_first_marker_row_to_round_over():
    gel = GelSightRenderer(SIDE, SIDE)
    rows = np.unique(gel.markers[:, 1])
    # a marker's rendered row changes once its shift carries it past the next half pixel
    thresholds = [(math.floor(y) + (0.5 if y % 1 < 0.5 else 1.5) - y) / PX_PER_N for y in rows]
    expected = math.ceil(min(thresholds) / 0.01 - 1e-9) * 0.01
    res = demos.shear_resolution(gel, pressed(), max_shear=1.0, steps=100)
    assert res["first_change_n"] == pytest.approx(expected)
    off = demos.shear_resolution(gel, np.zeros((SIDE // 2, SIDE // 2)), max_shear=1.0, steps=100)
    assert math.isnan(off["first_change_n"]) and off["distinct_images"] == 1


def test_token_keep_ratio_counts_changed_cells():
    change = np.zeros((2, 1, 8, 8), np.float32)  # 2 sensors, 1 channel, 8x8 -> 4x4 tokens of 2x2
    change[0, 0, 0, 0] = 0.05  # exactly the threshold: kept
    change[0, 0, 7, 7] = 0.049  # below: dropped
    change[1, 0, 2:4, 2:6] = 0.5  # two tokens of sensor 1
    assert analysis.token_keep_ratio(change, (4, 4), 0.05) == pytest.approx(3 / 32)
    with pytest.raises(ValueError, match="token grid"):
        analysis.token_keep_ratio(change, (3, 3), 0.05)


def test_steps_to_force_at_the_rate_limit():
    assert analysis.steps_to_force(0.06, 1.65, 15.0) == 1  # 0.05 grip units above: one step
    assert analysis.steps_to_force(0.06, 2.4, 15.0) == 1  # exactly 0.1 above: one step
    assert analysis.steps_to_force(0.06, 0.5, 15.0) == 0
    assert analysis.steps_to_force(0.0, 4.6, 15.0, rate=0.1) == 4


def test_pooled_policy_crushes():
    grips = np.array([[0.1, 0.2, np.nan], [0.1, 0.4, 0.6], [0.1, 0.3, 0.5]])
    crush = np.array([0.25, 0.7, 0.29])
    # median per step: 0.1, 0.3, 0.55 -> episode 0 crushed at step 1, episode 1 never, episode 2 at step 1
    assert analysis.pooled_policy_crushes(grips, crush).tolist() == [True, False, True]
    # mean per step: 0.1, 0.3, 0.55
    assert analysis.pooled_policy_crushes(grips, crush, "mean").tolist() == [True, False, True]
    assert analysis.pooled_policy_crushes(grips, np.array([0.35, 0.35, 0.35])).tolist() == [False, True, True]
    with pytest.raises(ValueError, match="statistic"):
        analysis.pooled_policy_crushes(grips, crush, "mode")


def test_history_rows():
    episode = np.array([0, 0, 0, 1, 1])
    frame_row = np.array([-1, 0, 1, 2, 3])
    np.testing.assert_array_equal(
        analysis.history_rows(frame_row, episode, np.array([2, 4]), 2), [[0, 1], [2, 3]]
    )
    with pytest.raises(ValueError, match="no frame 1 steps back"):
        analysis.history_rows(frame_row, episode, np.array([3]), 2)


def test_one_real_demo(tmp_path):
    demo = demos.roll_demos(1, seed_start=500_000)
    ep = demo.episodes
    assert ep["success"].tolist() == [True]
    assert ep["required_force"][0] == pytest.approx(ep["mass"][0] * G / (2 * ep["mu"][0]))
    s = demo.steps
    assert (s["phase"] == analysis.LIFT_PHASE).any() and demo.frames["rgb_diff"].shape[1:] == (2, SIDE, SIDE)
    path = tmp_path / "d.npz"
    demo.save(path)
    again = demos.DemoSet.load(path)
    np.testing.assert_array_equal(again.steps["action"], s["action"])
    rows = analysis.signal_rows(again)
    assert rows["marker_shift_px"][0] > 0 and 0 < rows["rgb_keep_ratio"][0] <= 1


def test_insert_offset_probe_reads_the_offset_from_the_first_touch_frame_of_real_resets():
    import insert_offset_probe

    rows = {
        r["input"]: r for r in insert_offset_probe.probe_rows(episodes=40, seed=300000, train_fraction=0.7)
    }
    assert set(rows) == {"touch, rgb", "touch, taxels", "camera"}
    # The pads' contact patch moves with the tube: both tactile forms give the offset to a fraction of a mm.
    for form in ("touch, rgb", "touch, taxels"):
        assert rows[form]["r2"] > 0.95 and rows[form]["rmse_mm"] < 1.0
    assert rows["camera"]["offset_sd_mm"] == rows["touch, rgb"]["offset_sd_mm"] > 3.0  # the same episodes


def test_insert_offset_probe_refuses_a_split_without_test_episodes():
    import insert_offset_probe

    with pytest.raises(ValueError, match="--train_fraction=0.99 of --episodes=40"):
        insert_offset_probe.probe_rows(episodes=40, seed=300000, train_fraction=0.99)
