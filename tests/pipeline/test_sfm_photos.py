"""A folder of photos as ``d2hc sfm`` reads it: EXIF (GPS, focal, camera, orientation), the
files it sets aside with the reason (not a photo, corrupt, duplicate), and the warnings a user
gets before SfM runs; and the georeferencing numerics on exact cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.georef import (fit_ground_similarity, kilometre_offset, position_residuals,
                             rotation_to_z, utm_crs)
from pipeline.sfm.photos import camera_groups, scan_photos
from pipeline.sfm.reconstruct import write_copies

PHOTOS = Path(__file__).resolve().parents[1] / "data" / "caliterra" / "photos"


def _photo(path, size=(64, 48), gps=(30.5, -98.25, 320.0), model="Cam A", focal=4.5,
           orientation=1, seed=0):
    pixels = np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3), np.uint8)
    image = Image.fromarray(pixels)
    exif = image.getexif()
    exif[0x010F], exif[0x0110], exif[0x0112] = "Maker", model, orientation
    exif.get_ifd(0x8769)[0x920A] = focal
    if gps is not None:
        lat, lon, alt = gps
        g = exif.get_ifd(0x8825)
        g[1], g[2] = ("N" if lat >= 0 else "S"), (abs(lat), 0.0, 0.0)
        g[3], g[4] = ("E" if lon >= 0 else "W"), (abs(lon), 0.0, 0.0)
        g[5], g[6] = 0, alt
    image.save(path, exif=exif.tobytes())
    return path


def test_exif_gps_focal_and_camera_are_read(tmp_path):
    _photo(tmp_path / "a.jpg", gps=(30.25, -98.5, 317.5))
    photo = scan_photos(tmp_path).photos[0]
    assert (photo.lat_deg, photo.lon_deg, photo.alt_m) == pytest.approx((30.25, -98.5, 317.5))
    assert (photo.make, photo.model, photo.focal_mm) == ("Maker", "Cam A", 4.5)
    assert (photo.width, photo.height, photo.orientation) == (64, 48, 1)


def test_bad_files_are_set_aside_with_the_reason(tmp_path):
    _photo(tmp_path / "a.jpg", seed=1)
    _photo(tmp_path / "b.jpg", seed=2)
    (tmp_path / "copy_of_a.jpg").write_bytes((tmp_path / "a.jpg").read_bytes())
    whole = (tmp_path / "b.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(whole[:len(whole) // 2])
    (tmp_path / "notes.txt").write_text("flight log")
    folder = scan_photos(tmp_path)
    assert [p.name for p in folder.photos] == ["a.jpg", "b.jpg"]
    assert "the same file as a.jpg" in folder.skipped["copy_of_a.jpg"]
    assert "not a readable image" in folder.skipped["cut.jpg"]
    assert "not a photo" in folder.skipped["notes.txt"]
    assert len([w for w in folder.warnings() if "skipped" in w]) == 3


def test_no_gps_no_exif_rotated_and_mixed_cameras_are_warned(tmp_path):
    _photo(tmp_path / "a.jpg", gps=None, seed=1)
    _photo(tmp_path / "b.jpg", gps=None, orientation=6, seed=2)
    _photo(tmp_path / "c.jpg", gps=None, model="Cam B", seed=3)
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "d.jpg")   # no EXIF
    folder = scan_photos(tmp_path)
    text = "\n".join(folder.warnings())
    assert "no photo has GPS" in text and "local frame" in text
    assert "1 photos have no EXIF focal length" in text
    assert "stored rotated" in text
    assert "photos from 4 cameras" in text           # A, A rotated (48x64), B, no EXIF
    rotated = next(p for p in folder.photos if p.name == "b.jpg")
    assert (rotated.width, rotated.height) == (48, 64)
    assert len(camera_groups(folder.photos)) == 4


def test_copies_are_upright_downscaled_and_keep_gps(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    _photo(photos / "r.jpg", size=(80, 40), orientation=6)
    write_copies(scan_photos(photos), tmp_path / "images", max_size_px=40)
    copy = scan_photos(tmp_path / "images").photos[0]
    assert (copy.width, copy.height, copy.orientation) == (20, 40, 1)
    assert copy.lat_deg == pytest.approx(30.5) and copy.focal_mm == 4.5


def test_a_folder_without_photos_is_an_error(tmp_path):
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(ValueError, match="no usable photos"):
        scan_photos(tmp_path)


def test_utm_zones_and_offsets():
    assert utm_crs(-98.09, 30.17) == "EPSG:32614"
    assert utm_crs(151.2, -33.8) == "EPSG:32756"
    assert utm_crs(5.5, 60.5) == "EPSG:32632"           # southern Norway's 32V
    assert kilometre_offset(np.array([[587619.0, 3338108.3, 317.0],
                                      [586999.9, 3339000.0, 0.0]])).tolist() == \
        [586000.0, 3338000.0, 0.0]


def test_the_ground_similarity_recovers_a_known_one_despite_altitude_drift():
    """Cameras on two flight lines, model = GPS moved by a known similarity; the GPS altitudes
    drift by up to 30 m and one GPS fix is 80 m off: scale, heading and the horizontal
    positions come back exactly, the outlier is found."""
    rng = np.random.default_rng(0)
    east = np.r_[np.zeros(8), np.full(8, 25.0)]
    north = np.r_[np.arange(8) * 12.0, np.arange(8) * 12.0]
    gps = np.stack([east + 500.0, north + 300.0, np.full(16, 350.0)], axis=1)
    axis = np.array([0.3, -0.2, 1.0])
    R_true = rotation_to_z(axis)                       # model up = R_true^T z
    scale_true = 0.25
    model = (gps - gps.mean(axis=0)) @ R_true / scale_true + rng.normal(0, 1e-9, gps.shape)
    measured = gps.copy()
    measured[:, 2] += np.linspace(0, 30, 16)          # barometric drift
    measured[5, 0] += 80.0                             # a wild fix
    up_model = R_true.T @ np.array([0.0, 0.0, 1.0])
    scale, R, t, inliers = fit_ground_similarity(model, up_model, measured, threshold_m=5.0)
    assert scale == pytest.approx(scale_true, rel=1e-6)    # gps = 0.25 R model + shift
    assert inliers.sum() == 15 and not inliers[5]
    fitted = scale * model @ R.T + t
    keep = np.arange(16) != 5
    np.testing.assert_allclose(fitted[keep, :2], gps[keep, :2], atol=1e-6)
    assert np.ptp(fitted[:, 2]) < 1e-6                # flat flight stays flat
    r = position_residuals(fitted[keep], gps[keep])
    assert r["rms_horizontal_m"] < 1e-6 and r["ce90_m"] < 1e-6


def test_the_ground_similarity_moves_smoothly_with_the_model_under_noisy_gps():
    """12 cameras on a line with consumer GPS (10 m noise against a 10 m threshold, as the
    caliterra photos have): models that differ by 8 cm on the ground (as two runs of COLMAP's
    threads may) are placed within a metre of each other, and the fit does no worse over all
    cameras than least squares. A fit to the hard RANSAC inliers alone moved these cameras by
    11 m (it picked other inliers for some of the models), and its RMS was 15.4 m against
    least squares' 13.5 m (this one 13.7 m)."""
    rng = np.random.default_rng(15)
    truth = np.stack([np.arange(12) * 9.0, np.zeros(12), np.full(12, 120.0)], axis=1)
    gps = truth + np.r_[rng.normal(0, 10.0, (12, 2)).T, [np.zeros(12)]].T
    model = truth / 8.0
    up = np.array([0.0, 0.0, 1.0])
    fits = []
    for k in range(20):
        jitter = np.random.default_rng(100 + k).normal(0, 0.01, model.shape)
        scale, R, t, _ = fit_ground_similarity(model + jitter, up, gps, threshold_m=10.0)
        fits.append(scale * (model + jitter) @ R.T + t)
    assert np.ptp(np.stack(fits), axis=0).max() < 1.0
    rms = position_residuals(fits[0], gps)["rms_horizontal_m"]
    m = model[:, 0] + 1j * model[:, 1]
    g = gps[:, 0] + 1j * gps[:, 1]
    a = np.vdot(m - m.mean(), g - g.mean()) / np.vdot(m - m.mean(), m - m.mean())
    least_squares = np.sqrt(np.mean(np.abs(g - g.mean() - a * (m - m.mean())) ** 2))
    assert rms < 1.05 * least_squares


def _pattern(tilt_deg: float, climb: int = 6):
    """A level lawnmower block (4 lines of 8 centres, 80 x 60 m at 100 m) after a ``climb``-photo
    climb from 40 m, in a model frame turned away from the world (true up = R^T z); the camera
    looks ``tilt_deg`` off nadir, always towards east, as a pitched airframe's would."""
    east, north = np.meshgrid(np.arange(8) * 80.0 / 7, np.arange(4) * 20.0)
    level = np.stack([east.ravel(), north.ravel(), np.full(32, 100.0)], axis=1)
    takeoff = np.stack([np.zeros(climb), np.linspace(-30, -5, climb),
                        np.linspace(40.0, 90.0, climb)], axis=1)
    world = np.r_[takeoff, level]
    R = rotation_to_z(np.array([0.2, -0.1, 1.0]))      # model = R^T world: true up R^T z
    t = np.radians(tilt_deg)
    view = np.array([np.sin(t), 0.0, -np.cos(t)])
    return world @ R, R.T @ np.array([0.0, 0.0, 1.0]), -(R.T @ view)


def test_the_flight_plane_gives_up_where_the_viewing_direction_is_pitched():
    from pipeline.georef import flight_plane_up

    centres, true_up, view_up = _pattern(tilt_deg=4.0)
    assert np.degrees(np.arccos(view_up @ true_up)) == pytest.approx(4.0)
    up, in_plane = flight_plane_up(centres, view_up)
    assert np.degrees(np.arccos(np.clip(up @ true_up, -1, 1))) < 1e-6   # the climb is left out
    assert in_plane.tolist() == [False] * 6 + [True] * 32


def test_no_flight_plane_for_a_strip_a_terrain_follower_or_a_plane_far_from_the_view():
    from pipeline.georef import flight_plane_up

    centres, _, view_up = _pattern(tilt_deg=4.0, climb=0)
    strip = centres[:8]                                  # one flight line: roll is free
    assert flight_plane_up(strip, view_up) is None
    rng = np.random.default_rng(2)
    world = centres @ rotation_to_z(np.array([0.2, -0.1, 1.0])).T
    hilly = world + np.c_[np.zeros((32, 2)), rng.uniform(-15, 15, 32)]   # terrain following
    model = hilly @ rotation_to_z(np.array([0.2, -0.1, 1.0]))
    assert flight_plane_up(model, view_up) is None
    sideways = np.cross(view_up, [1.0, 0.0, 0.0])        # cameras looking along the block
    assert flight_plane_up(centres, sideways / np.linalg.norm(sideways)) is None


def test_copies_and_features_of_other_settings_are_not_reused(tmp_path):
    from pipeline.sfm.reconstruct import SfmOptions, _start_afresh_if_settings_changed

    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.jpg").write_bytes(b"x")
    (tmp_path / "database.db").write_bytes(b"x")
    _start_afresh_if_settings_changed(tmp_path, SfmOptions(max_size_px=800))   # unknown: redo
    assert not (tmp_path / "images").exists() and not (tmp_path / "database.db").exists()
    (tmp_path / "images").mkdir()
    (tmp_path / "database.db").write_bytes(b"x")
    _start_afresh_if_settings_changed(tmp_path, SfmOptions(max_size_px=800, matcher="sequential"))
    assert (tmp_path / "database.db").exists()                 # matching settings: kept
    _start_afresh_if_settings_changed(tmp_path, SfmOptions(max_size_px=1600))
    assert not (tmp_path / "database.db").exists()


def _lawnmower_flight(lag_s: float, noise_m: float, seed: int = 0):
    """(model centres, model up, recorded GPS, capture times) of 4 flight lines of 8 photos,
    one every 2 s at 6 m/s, back and forth, with 8 s turns; the model is the true track / 8 in
    a turned frame; each photo's GPS fix is where the camera was ``lag_s`` before it (and
    ``noise_m`` of noise)."""
    from pipeline.georef import track_at

    times, points, clock = [], [], 0.0
    for line in range(4):
        for k in range(8):
            east = 12.0 * (k if line % 2 == 0 else 7 - k)
            times.append(clock)
            points.append((east, 30.0 * line, 100.0))
            clock += 2.0
        clock += 8.0
    times, world = np.array(times), np.array(points)
    fixes = track_at(times, world, times - lag_s)
    fixes[:, :2] += np.random.default_rng(seed).normal(0, noise_m, (len(times), 2))
    R = rotation_to_z(np.array([0.2, -0.1, 1.0]))
    return (world - world.mean(axis=0)) @ R / 8.0, R.T @ np.array([0.0, 0.0, 1.0]), fixes, times


def test_the_track_is_linear_between_positions_and_beyond_its_ends():
    from pipeline.georef import track_at

    times = np.array([0.0, 2.0, 2.0, 5.0])                   # two positions at one time: averaged
    points = np.array([[0.0, 0, 0], [2.0, 4, 0], [4.0, 0, 0], [6.0, 6, 3]])
    got = track_at(times, points, np.array([-1.0, 1.0, 2.0, 3.5, 7.0]))
    np.testing.assert_allclose(got, [[-1.5, -1, 0], [1.5, 1, 0], [3, 2, 0], [4.5, 4, 1.5],
                                     [8, 8.667, 5]], atol=1e-3)


def test_a_gps_lag_is_found_and_none_is_made_up():
    """Fixes 2.5 s behind the shutter on a lawnmower flight (lines flown both ways, so a lag
    is not a shift), with 3 m of GPS noise: the lag comes back within one step and the fit to
    where the camera was at each fix is within the noise; without a lag none is taken."""
    from pipeline.georef import GPS_LAG_STEP_S, estimate_gps_lag, track_at

    model, up, fixes, times = _lawnmower_flight(lag_s=2.5, noise_m=3.0)
    lag, without, with_lag = estimate_gps_lag(model, up, fixes, times, threshold_m=10.0)
    assert abs(lag - 2.5) <= GPS_LAG_STEP_S and with_lag < 0.5 * without
    where = track_at(times, model, times - lag)
    scale, R, t, _ = fit_ground_similarity(where, up, fixes, threshold_m=10.0)
    assert position_residuals(scale * where @ R.T + t, fixes)["rms_horizontal_m"] < 4.5
    # photos of one capture second (times in whole 4 s here): the track between them is unknown
    assert estimate_gps_lag(model, up, fixes, np.floor(times / 4) * 4, threshold_m=10.0)[0] == 0.0
    model, up, fixes, times = _lawnmower_flight(lag_s=0.0, noise_m=3.0, seed=1)
    assert estimate_gps_lag(model, up, fixes, times, threshold_m=10.0)[0] == 0.0


def test_capture_times_come_from_the_exif():
    """The caliterra photos' DateTimeOriginal: IMG_9383 13:20:51, IMG_9384 13:20:53, ...
    IMG_9394 13:21:14 (no sub-seconds)."""
    photos = scan_photos(PHOTOS).photos
    taken = np.array([p.taken_s for p in photos])
    assert [p.name for p in photos][:2] == ["IMG_9383.jpg", "IMG_9384.jpg"]
    assert taken[1] - taken[0] == 2.0 and taken[-1] - taken[0] == 23.0
    assert np.all(np.diff(taken) > 0)
