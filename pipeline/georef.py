"""Coordinate reference systems of scenes: whether a scene's coordinates can be in a CRS.

``scene.crs`` says the scene's coordinates are already in a projected CRS. A model in its own
SfM frame (a few units around the origin) stamped with a UTM zone would put the products
thousands of kilometres from the survey, so ``check_scene_in_crs`` refuses a CRS whose area of
use (pyproj's, in degrees of longitude and latitude) does not hold the scene's camera centres.

Convention: points are file coordinates (``Scene.to_file_coordinates``: the scene's own
coordinates plus its ``world_offset``), X east and Y north in the CRS's metres.
"""

from __future__ import annotations

import numpy as np

AREA_MARGIN_DEG = 0.5
"""How far outside the CRS's area of use (degrees) camera centres may lie: a block that crosses
a UTM zone's edge is still mapped in that zone, an SfM frame near (0, 0) is not."""


def check_scene_in_crs(centers_file: np.ndarray, crs: str, where: str = "scene.crs") -> None:
    """ValueError (one line) unless every point of ``centers_file`` (N, 3) lies within the area
    of use of ``crs`` (widened by ``AREA_MARGIN_DEG``). A CRS without an area of use (a custom
    proj string) is only checked for points it cannot project back to longitude and latitude."""
    import pyproj

    parsed = pyproj.CRS.from_user_input(crs)
    xy = np.asarray(centers_file, dtype=np.float64)[:, :2]
    to_lonlat = pyproj.Transformer.from_crs(parsed, parsed.geodetic_crs, always_xy=True)
    lon, lat = to_lonlat.transform(xy[:, 0], xy[:, 1], errcheck=False)
    lon, lat = np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
    span = (f"x {xy[:, 0].min():.1f}..{xy[:, 0].max():.1f}, "
            f"y {xy[:, 1].min():.1f}..{xy[:, 1].max():.1f}")
    hint = ("; leave scene.crs unset (products in a local ground frame) or georeference the "
            "model first (a model in its own SfM frame is in no CRS)")
    if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
        raise ValueError(f"{where}: {crs!r} ({parsed.name}) cannot map the scene's camera centres "
                         f"({span}) to longitude and latitude{hint}")
    area = parsed.area_of_use
    if area is None:
        return
    m = AREA_MARGIN_DEG
    inside = ((lon >= area.west - m) & (lon <= area.east + m)
              & (lat >= area.south - m) & (lat <= area.north + m))
    if not inside.all():
        raise ValueError(
            f"{where}: {crs!r} ({parsed.name}) is used within longitude {area.west:g}..{area.east:g}"
            f", latitude {area.south:g}..{area.north:g}, but {int((~inside).sum())} of "
            f"{len(inside)} camera centres ({span}) map to longitude {lon.min():.2f}..{lon.max():.2f}"
            f", latitude {lat.min():.2f}..{lat.max():.2f}: the scene's coordinates are not in that "
            f"CRS{hint}")


# --- georeferencing from GPS ------------------------------------------------------------------
def utm_crs(lon_deg: float, lat_deg: float) -> str:
    """``EPSG:326zz`` (north) or ``EPSG:327zz`` (south): the WGS 84 UTM zone holding the point,
    6-degree zones from 180 W, with the exceptions of southern Norway (32V) and Svalbard."""
    if not (-180.0 <= lon_deg <= 180.0 and -80.0 <= lat_deg <= 84.0):
        raise ValueError(f"longitude {lon_deg}, latitude {lat_deg}: outside the UTM zones "
                         "(80 S to 84 N)")
    zone = min(int((lon_deg + 180.0) // 6.0) + 1, 60)
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon_deg < 12.0:
        zone = 32
    elif 72.0 <= lat_deg <= 84.0 and 0.0 <= lon_deg < 42.0:
        zone = 31 if lon_deg < 9.0 else 33 if lon_deg < 21.0 else 35 if lon_deg < 33.0 else 37
    return f"EPSG:{(32700 if lat_deg < 0 else 32600) + zone}"


def lonlat_to_crs(lon_deg: np.ndarray, lat_deg: np.ndarray, alt_m: np.ndarray,
                  crs: str) -> np.ndarray:
    """(N, 3) float64 X (east), Y (north) in ``crs`` and Z = the altitude as given."""
    import pyproj

    to_crs = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    x, y = to_crs.transform(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
    return np.stack([np.asarray(x), np.asarray(y), np.asarray(alt_m, np.float64)], axis=-1)


def kilometre_offset(points: np.ndarray) -> np.ndarray:
    """(3,) whole kilometres at or below the points' smallest X and Y (Z 0): what a model in
    UTM metres keeps out of its float coordinates."""
    low = np.floor(np.asarray(points, np.float64)[:, :2].min(axis=0) / 1000.0) * 1000.0
    return np.array([low[0], low[1], 0.0])


def position_residuals(estimated: np.ndarray, measured: np.ndarray) -> dict[str, float]:
    """Camera centres (N, 3) against GPS positions (N, 3), metres: horizontal RMS, CE90 (90th
    percentile of the horizontal distance), LE90 (90th percentile of the vertical distance),
    and the largest horizontal distance, as aerial survey reports give them."""
    d = np.asarray(estimated, np.float64) - np.asarray(measured, np.float64)
    horizontal, vertical = np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])
    return {"num": int(len(d)), "rms_horizontal_m": float(np.sqrt(np.mean(horizontal ** 2))),
            "rms_vertical_m": float(np.sqrt(np.mean(vertical ** 2))),
            "ce90_m": float(np.percentile(horizontal, 90)),
            "le90_m": float(np.percentile(vertical, 90)),
            "max_horizontal_m": float(horizontal.max())}


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """(3, 3) proper rotation taking the unit vector ``up`` to +Z (the shortest such turn)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis, cos = np.cross(up, z), float(up @ z)
    sin = float(np.linalg.norm(axis))
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / sin
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * cross + (1 - cos) * cross @ cross


FLIGHT_PLANE_TOLERANCE = 0.01
"""A camera centre lies in the flight plane when it is within this share of the block's extent
of it (1.4 m over a 140 m block)."""
FLIGHT_PLANE_MIN_SHARE = 0.6
"""The flight plane gives the up direction only when this share of the cameras lies in it."""
FLIGHT_PLANE_MAX_TILT_DEG = 20.0
"""... and when its normal is within this angle of the cameras' mean anti-viewing direction."""


def flight_plane_up(centres: np.ndarray, view_up: np.ndarray, trials: int = 300, seed: int = 0
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """The up direction of a block flown level: the normal of the plane most camera centres lie
    in, robust to a climb, a descent or a stray photo off it.

    A drone on altitude hold keeps its cameras in one horizontal plane to within a metre or so,
    while its camera's mean viewing direction is off nadir by the airframe's pitch in flight
    (a few degrees: on the caliterra photos 3.2 degrees). RANSAC over triples of centres picks
    the plane with the most centres within ``FLIGHT_PLANE_TOLERANCE`` of the block's extent;
    least squares on those gives the normal, oriented like ``view_up`` (3,) (minus the mean
    viewing direction).

    Args: centres (N, 3) camera centres, any units.
    Returns: (up (3,) unit, in_plane (N,) bool), or None when the block gives no such plane:
    fewer than 4 centres, centres along a line (a single strip leaves the roll free), fewer than
    ``FLIGHT_PLANE_MIN_SHARE`` of them in one plane (terrain following, a 3D orbit), or a normal
    more than ``FLIGHT_PLANE_MAX_TILT_DEG`` from ``view_up``.
    """
    c = np.asarray(centres, np.float64)
    view_up = np.asarray(view_up, np.float64) / np.linalg.norm(view_up)
    n = len(c)
    if n < 4:
        return None
    centred = c - c.mean(axis=0)
    _, spread, axes = np.linalg.svd(centred, full_matrices=False)
    if spread[0] <= 0 or spread[1] < 0.1 * spread[0]:
        return None
    extent = float(np.ptp(centred @ axes[0]))      # the block's length along its main axis
    tolerance = FLIGHT_PLANE_TOLERANCE * extent
    rng = np.random.default_rng(seed)
    best = np.zeros(n, dtype=bool)
    for triple in (rng.choice(n, 3, replace=False) for _ in range(trials)):
        a, b, d = c[triple]
        normal = np.cross(b - a, d - a)
        length = np.linalg.norm(normal)
        if length < 1e-12 * extent ** 2:
            continue
        in_plane = np.abs((c - a) @ (normal / length)) <= tolerance
        if in_plane.sum() > best.sum():
            best = in_plane
    if best.sum() < max(4, FLIGHT_PLANE_MIN_SHARE * n):
        return None
    for _ in range(3):   # least squares on the inliers, then the inliers of that plane
        centre = c[best].mean(axis=0)
        sv, vt = np.linalg.svd(c[best] - centre, full_matrices=False)[1:]
        if sv[1] < 0.1 * sv[0]:
            return None
        normal = vt[2] if vt[2] @ view_up >= 0 else -vt[2]
        refit = np.abs((c - centre) @ normal) <= tolerance
        if refit.sum() < max(4, FLIGHT_PLANE_MIN_SHARE * n) or np.array_equal(refit, best):
            break
        best = refit
    if np.degrees(np.arccos(np.clip(normal @ view_up, -1.0, 1.0))) > FLIGHT_PLANE_MAX_TILT_DEG:
        return None
    return normal, best


GROSS_ERROR_FACTOR = 3.0
"""GPS fixes farther than this many ``threshold_m`` from the fit are left out of it (gross
errors); nearer ones all count, with Huber weights."""


def _weighted_plane_similarity(m: np.ndarray, g: np.ndarray, w: np.ndarray) -> tuple[complex,
                                                                                   complex]:
    """Weighted least squares ``g = a m + b`` in complex form (a = scale e^(i angle)):
    (a, b)."""
    w = w / w.sum()
    m0, g0 = m - w @ m, g - w @ g
    a = complex(np.vdot(w * m0, g0) / max(float(w @ np.abs(m0) ** 2), 1e-300))
    return a, complex(w @ g - a * (w @ m))


def _huber_plane_similarity(m: np.ndarray, g: np.ndarray, a: complex, b: complex,
                            delta: float) -> tuple[complex, complex]:
    """``g = a m + b`` (complex, as ``_weighted_plane_similarity``) fitted with Huber's loss
    (quadratic within ``delta`` metres, linear beyond) by reweighted least squares from
    (a, b): a convex problem, so the fit has one minimum, whatever the start."""
    reach = np.abs(m - m.mean()).max()   # how far a change of a moves a point
    for _ in range(100):
        w = delta / np.maximum(np.abs(g - (a * m + b)), delta)
        a_new, b_new = _weighted_plane_similarity(m, g, w)
        step = abs(a_new - a) * reach + abs(b_new - b)
        a, b = a_new, b_new
        if step < 1e-9 * max(1.0, delta):
            break
    return a, b


def fit_ground_similarity(centres_model: np.ndarray, up_model: np.ndarray, gps: np.ndarray,
                          threshold_m: float, trials: int = 500, seed: int = 0
                          ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """A similarity from model coordinates to GPS coordinates for aerial photos, robust to GPS
    altitude drift and to flight lines that leave a 3D fit's roll unconstrained.

    The model's ``up`` (3,) is turned to +Z; scale, heading and horizontal shift are fitted to
    the horizontal GPS positions: RANSAC over pairs of cameras (inliers within
    ``threshold_m``) starts it, then a Huber fit (weights 1 within ``threshold_m``, falling as
    1/residual beyond) over every camera within ``GROSS_ERROR_FACTOR`` thresholds of it, until
    that set stops changing. Every fix of consumer GPS counts: a fit to the RANSAC inliers
    alone changed its scale by 13% between runs of COLMAP that differed in float rounding (12
    caliterra photos, 8 of 12 "inliers", a different 8 each time); the Huber fit moves with its
    input as smoothly as least squares. The height shift is the median of GPS altitude minus
    scaled model height over the cameras fitted.

    Args: centres_model (N, 3), gps (N, 3) X east, Y north, Z altitude (metres), N >= 2.
    Returns: (scale, R (3, 3), t (3,), inliers (N,) bool: within ``threshold_m`` horizontally)
    with gps ~ scale R c + t.
    """
    c = np.asarray(centres_model, np.float64) @ rotation_to_z(up_model).T
    g = np.asarray(gps, np.float64)
    n = len(c)
    if n < 2:
        raise ValueError(f"need 2 or more cameras with GPS to georeference, got {n}")

    m, gg = c[:, 0] + 1j * c[:, 1], g[:, 0] + 1j * g[:, 1]   # horizontal positions, complex

    rng = np.random.default_rng(seed)
    best, start = np.zeros(n, dtype=bool), None
    pairs = rng.integers(0, n, size=(trials, 2))
    for i, j in pairs[pairs[:, 0] != pairs[:, 1]]:
        dm = m[j] - m[i]
        if abs(dm) < 1e-12:
            continue
        a = (gg[j] - gg[i]) / dm
        inliers = np.abs(gg - (a * m + (gg[i] - a * m[i]))) <= threshold_m
        if inliers.sum() > best.sum():
            best, start = inliers, (a, gg[i] - a * m[i])
    if best.sum() < 2:
        best = np.ones(n, dtype=bool)
        start = _weighted_plane_similarity(m, gg, np.ones(n))
    a, b = start
    fitted = None
    for _ in range(10):   # the cameras to fit, from the current fit; then the Huber fit to them
        kept = np.abs(gg - (a * m + b)) <= GROSS_ERROR_FACTOR * threshold_m
        if kept.sum() < 2:
            kept = best
        if fitted is not None and np.array_equal(kept, fitted):
            break
        fitted = kept
        a, b = _huber_plane_similarity(m[kept], gg[kept], a, b, threshold_m)
    scale, angle = abs(a), float(np.angle(a))
    heading = np.array([[np.cos(angle), -np.sin(angle), 0.0],
                        [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    R = heading @ rotation_to_z(up_model)
    moved = scale * np.asarray(centres_model, np.float64) @ R.T
    t = np.array([b.real, b.imag, np.median(g[fitted, 2] - moved[fitted, 2])])
    inliers = np.abs(gg - (a * m + b)) <= threshold_m
    return scale, R, t, inliers


GPS_LAG_MAX_S = 5.0
"""The largest lag of the GPS fixes behind the shutter that ``estimate_gps_lag`` looks for."""
GPS_LAG_STEP_S = 0.25
"""Its step (seconds)."""
GPS_LAG_MIN_GAIN = 0.2
"""A lag is taken only when it lowers the fit's Huber cost by this share of the cost without
one: one more free parameter lowers it a little on any survey."""
GPS_LAG_MIN_PHOTOS = 8
"""Fewest located photos with capture times a lag is estimated from."""


def track_at(times_s: np.ndarray, positions: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """(M, 3) the track through ``positions`` (N, 3) at ``times_s`` (N,), read at ``at_s``
    (M,): linear between positions (those of one time averaged), extended along its first and
    last segments beyond its ends."""
    track_t, index = np.unique(np.asarray(times_s, np.float64), return_inverse=True)
    track = np.zeros((len(track_t), 3))
    np.add.at(track, index, np.asarray(positions, np.float64))
    track /= np.bincount(index, minlength=len(track_t))[:, None]
    at = np.asarray(at_s, np.float64)
    out = np.stack([np.interp(at, track_t, track[:, k]) for k in range(3)], axis=1)
    if len(track_t) >= 2:
        for beyond, end, inner in ((at < track_t[0], 0, 1), (at > track_t[-1], -1, -2)):
            velocity = (track[end] - track[inner]) / (track_t[end] - track_t[inner])
            out[beyond] = track[end] + (at[beyond] - track_t[end])[:, None] * velocity
    return out


def _huber_cost(r: np.ndarray, delta: float) -> float:
    return float(np.where(r <= delta, 0.5 * r ** 2, delta * (r - 0.5 * delta)).sum())


def estimate_gps_lag(centres_model: np.ndarray, up_model: np.ndarray, gps: np.ndarray,
                     times_s: np.ndarray, threshold_m: float) -> tuple[float, float, float]:
    """How long the GPS fixes lag the shutter: (lag s, the fit's Huber cost without a lag, with
    it). A camera that stores the last fix it had (caliterra's 2014 compact: about 1.5 of its
    2 s photo intervals) records each photo where the camera was a moment before. Each lag,
    every ``GPS_LAG_STEP_S`` within +-``GPS_LAG_MAX_S``, is scored by the ground similarity
    (``fit_ground_similarity``) from the model's own track read that long before each photo
    (``track_at``: the SfM centres are precise, so reading them between photos does not
    average the GPS noise away, as reading the GPS track would) to the fixes as recorded. The
    best is kept only where it lowers the cost by ``GPS_LAG_MIN_GAIN`` (0 otherwise), and none
    is looked for where two photos share a capture time (EXIF's whole seconds for photos taken
    faster than one a second: the track between them is unknown; costs NaN). Shapes as
    ``fit_ground_similarity``, ``times_s`` (N,)."""
    centres, times = np.asarray(centres_model, np.float64), np.asarray(times_s, np.float64)
    if len(np.unique(times)) < len(times):
        return 0.0, float("nan"), float("nan")
    lags = np.arange(-GPS_LAG_MAX_S, GPS_LAG_MAX_S + GPS_LAG_STEP_S / 2, GPS_LAG_STEP_S)
    lags[np.argmin(np.abs(lags))] = 0.0
    costs = []
    for lag in lags:
        where = track_at(times, centres, times - lag)
        scale, R, t, _ = fit_ground_similarity(where, up_model, gps, threshold_m)
        r = np.hypot(*(scale * where @ R.T + t - gps)[:, :2].T)
        costs.append(_huber_cost(r, threshold_m))
    costs = np.array(costs)
    none, best = float(costs[lags == 0.0][0]), int(np.argmin(costs))
    if costs[best] <= (1.0 - GPS_LAG_MIN_GAIN) * none:
        return float(lags[best]), none, float(costs[best])
    return 0.0, none, none
