"""hcap sync: bright-pixel counting, flash events with sub-frame onsets, matching, clock fit, CLI.

Ground truth comes from the renderer (hcap.synthetic.flashes), whose frames integrate rectangular
flashes over each exposure in world time, and from the real videos in ../shared/data/video.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib

import cv2
import numpy as np
import pytest

from hcap._shared import REPO_ROOT
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io.frames import Frame, FrameSource
from hcap.sync import (BrightnessConfig, EventConfig, MatchConfig, MatchError, SyncConfig, count_bright, detect, fit_clock,
                       match_events, onset_from_lit_fractions, synchronize)
from hcap.sync.events import lit_fractions
from hcap.synthetic.flashes import FlashScene, RenderedCamera, true_clock_map, write_image_folder


# ---------------------------------------------------------------- bright pixels


@pytest.mark.parametrize("shape,dtype", [((48, 64, 3), np.uint8), ((48, 64), np.uint8), ((30, 40, 3), np.uint16),
                                         ((30, 40, 4), np.uint8), ((20, 10, 3), np.float32)])
def test_count_bright_matches_numpy(shape, dtype):
    rng = np.random.default_rng(3)
    white = 1.0 if dtype == np.float32 else np.iinfo(dtype).max
    img = (rng.random(shape) * white).astype(dtype)
    level = 0.9 * white
    ref = (img >= level) if img.ndim == 2 else (img >= level).any(axis=2)
    assert count_bright(img, level) == int(ref.sum())


# ---------------------------------------------------------------- sub-frame onset


@pytest.mark.parametrize("fps", [30.0, 25.0, 23.976])
def test_onset_from_exact_lit_fractions_is_exact(fps):
    # The renderer's exposure overlaps are the physics the estimator inverts: given them exactly,
    # the onset must come back exactly, wherever in a frame the flash starts.
    for start in np.linspace(1.0, 1.0 + 1.0 / fps, 7):
        cam = RenderedCamera(FlashScene((float(start),)), fps=fps, duration_s=3.0)
        idx = np.arange(int(start * fps) - 2, int(start * fps) + 6)
        lit = np.array([cam.flash_light(int(i)) for i in idx])
        on, end = onset_from_lit_fractions(idx / fps, lit, 1.0 / fps, lit_min=1e-9)
        assert on == pytest.approx(start, abs=1e-9)
        assert end == pytest.approx(start + 0.1, abs=1e-9)


def test_lit_fractions_measured_from_noisy_frames():
    # Noise, auto exposure reacting to the flash, a moving disc: the per-pixel estimate must still
    # give the light each frame integrated (the renderer's exact overlap) within a few percent.
    cam = RenderedCamera(FlashScene((2.0 + 0.37 / 30,)), fps=30.0, duration_s=3.0, seed=5)
    frames = [f.image for f in cam]
    first = int(2.0 * 30)
    window = list(range(first - 1, first + 5))
    truth = np.array([cam.flash_light(i) for i in window])
    peak = window.index(first + 1)
    est, method = lit_fractions([frames[i] for i in window], [frames[i] for i in range(first - 4, first - 1)],
                                peak, 255.0, EventConfig(), after=[frames[i] for i in range(first + 5, first + 8)])
    assert method == "unsaturated"
    assert np.max(np.abs(est - truth)) < 0.05, (est, truth)


def test_flash_lighting_the_whole_view_is_timed_within_half_a_frame():
    # Known limit: when the flash lights (and mostly saturates) the whole view, auto exposure's
    # gain change cannot be measured on unlit pixels; onsets stay sub-frame but not 0.1 frame
    # (measured <= 0.31 frame over 30/25/23.976 fps; see docs/sync.md).
    for fps, phase in ((30.0, 0.4), (25.0, 0.8), (23.976, 0.1)):
        onsets = (2.0 + phase / fps, 4.1 + (1 - phase) / fps)
        cam = RenderedCamera(FlashScene(onsets, flash_radius=2.0), fps, duration_s=6.0, seed=3)
        _, det = detect(cam)
        assert len(det.events) == 2
        err = np.abs(np.array([e.onset_s for e in det.events]) - cam.flash_onsets_stream_s()) * fps
        assert np.max(err) < 0.5, err


# ---------------------------------------------------------------- detection


def test_no_flash_in_auto_exposed_moving_scene():
    # Strong room-light swings followed by auto exposure and a moving bright disc: no events.
    scene = FlashScene((), ambient_swing=0.6, ambient_period_s=4.0)
    _, det = detect(RenderedCamera(scene, fps=30.0, duration_s=20.0, seed=2))
    assert det.events == []


@pytest.mark.parametrize("duration_s,rejected", [(0.8, 1), (30.0, 0)])
def test_long_bright_run_is_not_a_flash(duration_s, rejected):
    # 0.8 s of light is seen and rejected as too long; a light switched on for good is a step,
    # which the centred running median follows without any excess at all.
    scene = FlashScene((3.0,), flash_duration_s=duration_s)
    _, det = detect(RenderedCamera(scene, fps=25.0, duration_s=8.0, auto_exposure=False))
    assert det.events == [] and len(det.rejected_long) == rejected


class _TenBitGrey(FrameSource):
    """A rendered camera as a 10-bit single-channel uint16 stream (like a depth camera's IR)."""

    def __init__(self, cam):
        self.cam, self.fps, self.timestamps, self.path = cam, cam.fps, None, cam.path

    def __len__(self):
        return len(self.cam)

    def __iter__(self):
        for f in self.cam:
            yield Frame(f.index, f.time_s, f.image[..., 1].astype(np.uint16) * 4)


def test_ten_bit_grey_stream_with_white_level():
    cam = RenderedCamera(FlashScene((2.0 + 0.4 / 30,)), 30.0, duration_s=4.0, seed=9)
    _, det = detect(_TenBitGrey(cam))
    assert det.events == []          # 0.9 of 65535 is never reached by 10-bit data
    _, det = detect(_TenBitGrey(cam), SyncConfig(brightness=BrightnessConfig(white=1020.0)))
    assert len(det.events) == 1 and det.events[0].timing == "unsaturated"
    assert abs(det.events[0].onset_s - cam.flash_onsets_stream_s()[0]) < 0.1 / 30


# ---------------------------------------------------------------- matching


def test_match_events_with_missed_and_spurious_flashes():
    ta = np.array([10.0, 12.5, 17.0, 18.0, 25.2])
    true_rate, true_off = 1.0 + 3e-5, 150.25
    tb = true_rate * ta + true_off
    tb = np.delete(tb, 2)                    # B missed the third flash
    tb = np.sort(np.r_[tb, 140.0])           # and saw something else before A started
    fit = match_events(ta, tb, MatchConfig())
    assert [(int(i), int(j)) for i, j in fit.pairs] == [(0, 1), (1, 2), (3, 3), (4, 4)]
    assert fit.rate == pytest.approx(true_rate, abs=1e-9) and fit.offset_s == pytest.approx(true_off, abs=1e-6)
    # The same with the rate fixed to 1: the offset is the mean difference.
    fit1 = match_events(ta, tb, MatchConfig(fit_rate=False))
    assert fit1.rate == 1.0 and not fit1.rate_fitted


def test_match_events_ambiguous_and_empty():
    with pytest.raises(MatchError, match="ambiguous"):
        match_events([5.0], [1.0, 3.0])      # one flash in A, two candidates in B
    with pytest.raises(MatchError, match="ambiguous"):
        match_events([0.0, 2.0, 4.0], [10.0, 12.0, 14.0, 16.0])  # evenly spaced: offsets 10 and 12 both pair all three
    with pytest.raises(MatchError):
        match_events([], [1.0])


def test_synchronize_ambiguous_single_flash_is_an_error():
    # A saw one of two flashes: which one cannot be told, so no offset is guessed.
    scene = FlashScene((2.0, 4.5))
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=6.0, missed=(1,), seed=1)
    b = RenderedCamera(scene, 25.0, 0.5, duration_s=5.5, seed=2)
    with pytest.raises(InputError, match="cannot be matched: ambiguous"):
        synchronize(a, b)


def test_fit_clock_against_polyfit():
    rng = np.random.default_rng(0)
    ta = np.sort(rng.uniform(100, 400, 8))
    tb = 0.99993 * ta - 61.7 + rng.normal(0, 1e-3, 8)
    rate, off = fit_clock(ta, tb)
    ref = np.polyfit(ta, tb, 1)
    assert rate == pytest.approx(ref[0], abs=1e-9) and off == pytest.approx(ref[1], abs=1e-6)


# ---------------------------------------------------------------- end to end on rendered streams


FLASHES = (4.31, 6.137, 9.912, 11.05, 13.48)  # world seconds after the later camera started; irregular


@pytest.mark.parametrize("fps_a,fps_b,start_a,start_b,missed_a,missed_b", [
    (30.0, 25.0, 0.0, 120.0, (), (2,)),          # B starts 2 min later and missed a flash
    (25.0, 23.976, 95.5, 0.0, (1,), ()),         # A starts 1.6 min later and missed one
    (23.976, 30.0, 0.0, 150.3, (), (4,)),        # B starts 2.5 min later, missed the last
])
def test_sync_rendered_offset_within_a_tenth_of_a_frame(fps_a, fps_b, start_a, start_b, missed_a, missed_b):
    late = max(start_a, start_b)
    scene = FlashScene(tuple(late + t for t in FLASHES))
    end = late + 16.0
    a = RenderedCamera(scene, fps_a, start_a, duration_s=end - start_a, missed=missed_a, seed=11)
    b = RenderedCamera(scene, fps_b, start_b, duration_s=end - start_b, missed=missed_b, seed=12)
    res = synchronize(a, b)
    true_rate, true_off = true_clock_map(a, b)
    frame = 1.0 / max(fps_a, fps_b)          # the shorter frame period: the stricter target
    # Every visible flash found, each onset within 0.1 frame of the truth.
    for est, cam in ((res.events_a_s, a), (res.events_b_s, b)):
        truth = cam.flash_onsets_stream_s()
        assert len(est) == len(truth)
        assert np.max(np.abs(np.array(est) - truth)) < 0.1 / cam.fps
    assert len(res.matched) == len(FLASHES) - 1
    assert res.confidence == pytest.approx((len(FLASHES) - 1) / len(FLASHES))   # one stream missed one
    # Default (rate fitted): the map is right to 0.1 frame where the flashes are ...
    ta_true = np.array(a.flash_onsets_stream_s())
    assert np.max(np.abs(res.a_to_b(ta_true) - (true_rate * ta_true + true_off))) < 0.1 * frame
    # ... and over all the time both cameras recorded (A's clock).  offset_s itself is the map at
    # t_a = 0, minutes outside B's recording here, an extrapolation of the fitted rate.
    lo, hi = max(0.0, -true_off / true_rate), min(len(a) / fps_a, (len(b) / fps_b - true_off) / true_rate)
    t = np.linspace(lo, hi, 50)
    assert np.max(np.abs(res.a_to_b(t) - (true_rate * t + true_off))) < 0.1 * frame
    assert abs(res.rate - true_rate) < 1e-3
    # The clocks run at the same rate here: the F-test keeps rate 1, so offset_s itself (the map at
    # t_a = 0, minutes from the flashes) is right too, not an extrapolation of timing noise.
    assert not res.rate_fitted and res.rate == 1.0
    assert abs(res.offset_s - true_off) < 0.1 * frame, (res.offset_s - true_off) / frame
    # ... and with the rate fixed (true rate 1 here) the offset itself is within 0.1 frame.
    # (The same events matched again with --no-fit-rate: no need to decode the streams twice.)
    fixed = match_events(res.fit_times_a, res.fit_times_b, MatchConfig(fit_rate=False))
    assert fixed.rate == 1.0 and fixed.pairs == res.matched
    assert abs(fixed.offset_s - true_off) < 0.1 * frame, (fixed.offset_s - true_off) / frame


def test_sync_rendered_clock_drift_fitted():
    # B's clock runs 100 ppm fast: over 60 s that is 6 ms (0.18 frame); the fitted rate removes it.
    scene = FlashScene((4.2, 20.7, 41.3, 63.9))
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=67.0, seed=3)
    b = RenderedCamera(scene, 25.0, 2.4, duration_s=64.0, clock_rate=1.0001, seed=4)
    res = synchronize(a, b)
    true_rate, true_off = true_clock_map(a, b)
    assert res.rate_fitted and abs(res.rate - true_rate) < 1e-5
    assert abs(res.offset_s - true_off) < 0.1 / 30.0
    fixed = match_events(res.fit_times_a, res.fit_times_b, MatchConfig(fit_rate=False))
    assert fixed.max_residual_s > 2e-3      # a rate of 1 cannot explain the drift


def test_sync_with_jittered_frame_times_from_timestamps(tmp_path):
    # Frames start up to 8 ms (a quarter frame) early or late; the stream's timestamps say when.
    # Going through a timestamps CSV, as `--timestamps-b` does, the onsets stay within 0.1 frame.
    scene = FlashScene((2.3, 3.71, 5.05))
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=7.0, seed=31)
    b = RenderedCamera(scene, 30.0, 0.61, duration_s=6.0, seed=32, jitter_s=0.008)
    csv = tmp_path / "b.csv"
    csv.write_text("t_s\n" + "".join(f"{t:.9f}\n" for t in b.timestamps))
    from hcap.io import read_timestamps_csv

    b.timestamps = read_timestamps_csv(csv)
    res = synchronize(a, b)
    rate, off = true_clock_map(a, b)
    assert np.max(np.abs(np.array(res.events_b_s) - b.flash_onsets_stream_s())) < 0.1 / 30
    t = np.array(a.flash_onsets_stream_s())
    assert np.max(np.abs(res.a_to_b(t) - (rate * t + off))) < 0.1 / 30
    # Ignoring the timestamps (index / fps) costs up to the jitter.
    b.timestamps = None
    res_plain = synchronize(a, b)
    assert np.max(np.abs(np.array(res_plain.events_b_s) - b.flash_onsets_stream_s())) > 0.1 / 30


def test_single_flash_rate_is_one():
    scene = FlashScene((3.21,))
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=6.0, seed=7)
    b = RenderedCamera(scene, 23.976, 1.1, duration_s=5.0, seed=8)
    res = synchronize(a, b)
    _, true_off = true_clock_map(a, b)
    assert res.rate == 1.0 and not res.rate_fitted and len(res.matched) == 1
    assert abs(res.offset_s - true_off) < 0.1 / 30.0


# ---------------------------------------------------------------- real data


def test_megamind_injected_bright_frames(shared_data):
    path = shared_data("video/Megamind_bugy.avi")
    _, det = detect(path)
    frames = [e.peak_frame for e in det.events]
    assert frames == [40, 100]                     # the two large injected frames, nothing else
    assert all(e.first_frame == e.last_frame for e in det.events)   # one-frame events
    for e in det.events:
        assert e.onset_s == pytest.approx(e.peak_frame / 30.0, abs=1e-6)
    # The smaller injections (a thin line at 10, dim marks at 30 and 115) brighten less than the
    # default 5 % of the frame; lowering the threshold to 2 % admits the line at frame 10, but
    # never the dark drops at 80 and 95.
    cfg = SyncConfig(events=EventConfig(min_rise_fraction=0.02))
    _, det2 = detect(path, cfg)
    frames2 = [e.peak_frame for e in det2.events]
    assert {10, 40, 100} <= set(frames2)
    assert not {30, 115} & set(frames2) and not {80, 95} & set(frames2)


def test_vtest_has_no_flash(shared_data, tmp_path):
    path = shared_data("video/vtest.avi")
    out = tmp_path / "sync.json"
    proc = subprocess.run([sys.executable, "-m", "hcap", "sync", str(path), str(path), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "vtest.avi: no flash found" in lines[0], proc.stderr
    assert proc.stdout == "" and not out.exists()


# ---------------------------------------------------------------- CLI


def test_cli_writes_sync_json_and_plot(tmp_path):
    from hcap.cli import main

    scene = FlashScene((1.7, 3.05, 5.61))
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=8.0, seed=21)
    b = RenderedCamera(scene, 25.0, 0.83, duration_s=7.0, seed=22, missed=(1,))
    fa, fb = write_image_folder(a, tmp_path / "a"), write_image_folder(b, tmp_path / "b")
    # A's frame times from a timestamps CSV on a device clock that started long ago.
    (tmp_path / "a.csv").write_text("t_ms\n" + "".join(f"{(1000.0 + i / 30.0) * 1e3:.6f}\n" for i in range(len(a))))
    out, png = tmp_path / "sync.json", tmp_path / "sync.png"
    rc = main(["-q", "sync", str(fa), str(fb), "--out", str(out), "--plot", str(png),
               "--timestamps-a", str(tmp_path / "a.csv"), "--fps-b", "25"])
    assert rc == 0
    d = json.loads(out.read_text())
    for key in ("offset_s", "rate", "fps_a", "fps_b", "events_a_s", "events_b_s", "matched", "residual_s",
                "events_a_frames", "events_b_frames", "confidence", "events_a", "offset_at_events_s"):
        assert key in d, key
    true_rate, true_off = true_clock_map(a, b)
    assert d["rate"] == 1.0 or abs(d["rate"] - 1.0) < 1e-3
    # A's clock reads 1000 s more than frame index / fps: t_b = rate (t_a - 1000) + offset.
    mapped = d["rate"] * (1000.0 + 3.0) + d["offset_s"]
    assert abs(mapped - (true_rate * 3.0 + true_off)) < 0.1 / 30.0
    assert d["fps_a"] == pytest.approx(30.0, rel=1e-6) and d["fps_b"] == 25.0
    assert len(d["events_a_s"]) == 3 and len(d["events_b_s"]) == 2 and d["matched"] == [[0, 0], [2, 1]]
    assert d["unmatched_a"] == [1]
    assert d["events_a_frames"] == [int(np.floor(t * 30)) for t in (1.7, 3.05, 5.61)]
    # The clock is fitted on flash midpoints by default; they are 0.05 s after the onsets here.
    assert d["event_time"] == "midpoint"
    assert np.allclose(np.array(d["matched_s"])[:, 0] - np.array(d["events_a_s"])[[0, 2]], 0.05, atol=0.1 / 30)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 600


def test_cli_bad_input(tmp_path):
    from hcap.cli import main

    scene = FlashScene((1.0,))
    folder = write_image_folder(RenderedCamera(scene, 30.0, duration_s=2.0), tmp_path / "a")
    out = tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "hcap", "sync", str(folder), str(folder), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "frame rate unknown: give --fps-a" in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[events]\nmin_rise = 0.1\n")
    assert main(["-q", "sync", str(folder), str(folder), "--fps-a", "30", "--fps-b", "30", "--out", str(out),
                 "--config", str(bad)]) == 1
    with pytest.raises(SystemExit) as exc:
        main(["sync", str(folder)])
    assert exc.value.code == 2


def test_config_file_mirrors_defaults():
    path = REPO_ROOT / "configs" / "sync.toml"
    assert load_config(SyncConfig, path) == SyncConfig()
    data = tomllib.loads(path.read_text())
    defaults = SyncConfig()
    for section in ("brightness", "events", "matching"):
        names = {f.name for f in dataclasses.fields(getattr(defaults, section))}
        assert set(data[section]) == names, section


# ---------------------------------------------------------------- flashes short of white, short shutters


def _grey_scene_pair(exposure_a: float, exposure_b: float):
    # A mid-grey wall (mean ~100 levels, little texture, no bright object) that the flash lifts by
    # ~110 levels at its centre: almost no pixel reaches 0.9 of white, so only the rise against
    # the scene finds the flash.  Auto exposure, room-light swing and sensor noise as usual.
    scene = FlashScene(tuple(2.0 + t for t in FLASHES), flash_strength=1.1)
    kw = dict(texture=0.1, motion=False)
    a = RenderedCamera(scene, 30.0, 0.0, duration_s=18.0, seed=11, exposure_fraction=exposure_a, **kw)
    b = RenderedCamera(scene, 25.0, 2.0, duration_s=16.0, seed=12, exposure_fraction=exposure_b, **kw)
    return a, b


def test_flash_short_of_white_with_half_frame_exposure_syncs_within_a_tenth_of_a_frame():
    a, b = _grey_scene_pair(0.5, 1.0)
    first = next(iter(a)).image
    assert 90 < first.mean() < 110
    # Near-white pixels alone (the old detector) find nothing.
    _, det_white = detect(a, SyncConfig(brightness=BrightnessConfig(rise_fraction=0.0)))
    assert det_white.events == []
    res = synchronize(a, b)
    rate, off = true_clock_map(a, b)
    assert len(res.matched) == len(FLASHES)
    assert all(e.timing == "unsaturated" for e in res.events_a + res.events_b)
    # Each camera's exposure measured from the flashes (A's shutter is open half the frame).
    assert res.exposure_source == "measured"
    assert abs(res.exposure_a_s * 30.0 - 0.5) < 0.1 and abs(res.exposure_b_s * 25.0 - 1.0) < 0.1
    t = np.array(a.flash_onsets_stream_s())
    assert np.max(np.abs(res.a_to_b(t) - (rate * t + off))) < 0.1 / 30.0
    # Assuming the shutter open all frame long (the old default) is a quarter frame off.
    given = synchronize(a, b, SyncConfig(events=EventConfig(exposure_fraction=1.0)))
    assert np.max(np.abs(given.a_to_b(t) - (rate * t + off))) > 0.2 / 30.0


def test_equal_short_exposures_sync_within_a_tenth_of_a_frame():
    # Both cameras at half-frame exposure: when the flashes do not pin the exposures down, the
    # frame period is assumed, and the common bias cancels in the clock map.
    a, b = _grey_scene_pair(0.5, 0.5)
    res = synchronize(a, b)
    rate, off = true_clock_map(a, b)
    t = np.array(a.flash_onsets_stream_s())
    assert res.exposure_source in ("measured", "assumed")
    assert np.max(np.abs(res.a_to_b(t) - (rate * t + off))) < 0.1 / 30.0
