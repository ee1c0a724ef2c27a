"""ZNCC plane sweep on analytically rendered textured planes, against a brute-force volume."""

import math
import sys

import pytest
import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

from model.hypotheses import DepthSampling
from model.planesweep import PlaneSweepConfig, plane_sweep_depth
from model.warping import HomographyWarper

H, W = 48, 64
FOCAL = 60.0
FRONTO = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)


def _intrinsics():
    return torch.tensor([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]],
                        dtype=torch.float64)


def _pose(yaw_deg, centre):
    """cam_from_world of a camera at ``centre`` (world = reference camera) turned by ``yaw_deg``."""
    a = math.radians(yaw_deg)
    R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                     dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = -R @ torch.tensor(centre, dtype=torch.float64)
    return T


def _hash_noise(X, Y, cell_m):
    """Value noise: hashed lattice values, smoothstep-interpolated (continuous on the plane)."""
    u, v = X / cell_m, Y / cell_m
    i, j = torch.floor(u), torch.floor(v)
    fu, fv = u - i, v - j
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)

    def h(a, b):
        return torch.frac(torch.sin(a * 127.1 + b * 311.7) * 43758.5453)

    top = h(i, j) * (1 - fu) + h(i + 1, j) * fu
    bottom = h(i, j + 1) * (1 - fu) + h(i + 1, j + 1) * fu
    return top * (1 - fv) + bottom * fv


def _texture(X, Y):
    """RGB (3, ...) high-frequency pattern: sinusoids of 3-8 px wavelength at 4 m + hashed noise."""
    base = (torch.sin(37.0 * X + 5.0 * Y) + torch.sin(23.0 * Y - 11.0 * X)
            + 0.7 * torch.sin(51.0 * X - 43.0 * Y) + 2.5 * _hash_noise(X, Y, 0.15))
    return torch.stack([base, 0.8 * base + 0.2 * torch.sin(29.0 * X), 0.6 * base + 0.5])


def _surface_points(K, cam_from_world, normal, offset):
    """World points (3, H, W) where the camera's pixel rays meet the plane normal . X = offset."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    rays = torch.linalg.inv(K) @ torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    world_from_cam = torch.linalg.inv(cam_from_world)
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3:]
    rays = R @ rays
    s = (offset - normal @ c) / (normal @ rays)
    return (c + rays * s).reshape(3, H, W)


def _render(K, cam_from_world, normal, offset):
    X = _surface_points(K, cam_from_world, normal, offset)
    return _texture(X[0], X[1])


def _look_at(centre, target=(0.0, 0.0, 4.2)):
    """cam_from_world of a camera at ``centre`` looking at ``target``, image y along world +y."""
    c, t = torch.tensor(centre, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    z = (t - c) / (t - c).norm()
    x = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), z)
    x = x / x.norm()
    R = torch.stack([x, torch.linalg.cross(z, x), z])
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, -R @ c
    return T


def _rig(num_src=2):
    centres = [(0.5, 0.0, 0.0), (-0.3, 0.4, 0.0), (0.1, -0.45, 0.05)][:num_src]
    K = torch.stack([_intrinsics()] * (num_src + 1))[None]
    T = torch.stack([torch.eye(4, dtype=torch.float64)] + [_look_at(c) for c in centres])[None]
    return K, T


def _scene(normal, offset, num_src=2):
    """Images (1, V, 3, H, W) float32, K, T, true reference depth (H, W), and the pixels whose
    7x7 window lies inside every source view (with a pixel of margin)."""
    K, T = _rig(num_src)
    images = torch.stack([_render(K[0, v], T[0, v], normal, offset) for v in range(num_src + 1)])
    X = _surface_points(K[0, 0], T[0, 0], normal, offset)
    depth = X[2]
    inside = torch.ones(H, W, dtype=torch.bool)
    for v in range(1, num_src + 1):
        p = K[0, v] @ (T[0, v, :3, :3] @ X.reshape(3, -1) + T[0, v, :3, 3:])
        x, y = (p[0] / p[2]).reshape(H, W), (p[1] / p[2]).reshape(H, W)
        inside &= (x >= 4) & (x <= W - 5) & (y >= 4) & (y <= H - 5)
    return images[None].float(), K, T, depth, inside


def _hypotheses(num_depths=16):
    return DepthSampling(num_depths=num_depths, spacing="inverse_depth").hypotheses(
        torch.tensor([2.0], dtype=torch.float64), torch.tensor([12.0], dtype=torch.float64))


def test_fronto_parallel_plane_recovers_the_nearest_hypothesis():
    hyp = _hypotheses()
    inv = 1 / hyp[0]
    true_depth = 1 / (inv[9] + 0.3 * (inv[10] - inv[9])).item()       # 0.3 steps past plane 9
    images, K, T, _, valid = _scene(FRONTO, true_depth)
    assert valid.float().mean() > 0.5
    est = plane_sweep_depth(images, K, T, hyp)
    correct = est.depth[0] == hyp[0, 9].float()
    assert correct[valid].float().mean() > 0.98
    assert est.prob[0][valid].median() > 0.8
    assert (est.prob[0][valid] > 0.4).float().mean() > 0.95
    assert torch.isfinite(est.prob).all() and torch.isfinite(est.depth).all()


@pytest.mark.parametrize("refinement", ["none", "parabola"])
def test_slanted_plane_within_one_step(refinement):
    normal = torch.tensor([0.25, -0.15, 1.0], dtype=torch.float64)
    images, K, T, depth, valid = _scene(normal, 4.2)
    hyp = _hypotheses(24)
    est = plane_sweep_depth(images, K, T, hyp, PlaneSweepConfig(refinement=refinement))
    inv_step = (1 / hyp[0, 0] - 1 / hyp[0, -1]) / 23
    err_steps = ((1 / est.depth[0].double() - 1 / depth) / inv_step).abs()[valid]
    spanned = (hyp[0] > depth[valid].min()) & (hyp[0] < depth[valid].max())
    assert spanned.sum() >= 3
    assert (err_steps <= 1.0).float().mean() > 0.95
    if refinement == "none":
        assert err_steps.mean() > 0.15          # WTA error is ~uniform in [0, 0.5] steps
    else:
        assert err_steps.mean() < 0.12          # the parabola vertex lands between planes


def test_exposure_change_of_a_source_keeps_the_depths():
    hyp = _hypotheses()
    normal = torch.tensor([0.1, 0.2, 1.0], dtype=torch.float64)
    images, K, T, _, _ = _scene(normal, 4.0)
    est = plane_sweep_depth(images, K, T, hyp)
    changed = images.clone()
    changed[:, 1] = 1.3 * changed[:, 1] + 0.25
    changed[:, 2] = 0.6 * changed[:, 2] - 0.1
    again = plane_sweep_depth(changed, K, T, hyp)
    assert (again.depth == est.depth).float().mean() > 0.999
    assert torch.allclose(again.prob, est.prob, atol=1e-4)


def _seen_at_every_depth(K, T, hyp, margin_px=4):
    """Reference pixels whose window stays inside every source view at every hypothesis."""
    warper = HomographyWarper(K, T, H, W, dtype=torch.float64)
    ok = torch.ones(H, W, dtype=torch.bool)
    for d in hyp.unbind(1):
        g = warper.sample_grid(d)[0]
        x, y = (g[..., 0] + 1) * (W - 1) / 2, (g[..., 1] + 1) * (H - 1) / 2
        inside = (x >= margin_px) & (x <= W - 1 - margin_px) & (y >= margin_px) & (y <= H - 1 - margin_px)
        ok &= inside.all(0)
    return ok


@pytest.mark.parametrize("confidence", ["winner", "shift"])
def test_textureless_and_ramp_images_give_low_confidence(confidence):
    hyp = _hypotheses()
    K, T = _rig()
    cfg = PlaneSweepConfig(confidence=confidence)
    flat = torch.full((1, 3, 3, H, W), 0.5)
    est = plane_sweep_depth(flat, K, T, hyp, cfg)
    assert torch.isfinite(est.prob).all() and torch.isfinite(est.depth).all()
    if confidence == "winner":
        assert torch.allclose(est.prob, torch.full_like(est.prob, 1 / 16))
    assert (est.prob < 0.25).all()
    # A linear ramp correlates perfectly at every depth: ambiguous wherever all depths are seen.
    xs = torch.arange(W, dtype=torch.float32)
    ramp = (xs / W).expand(1, 3, 3, H, W).contiguous()
    interior = _seen_at_every_depth(K, T, hyp)
    assert interior.sum() > 200
    est = plane_sweep_depth(ramp, K, T, hyp, cfg)
    assert torch.isfinite(est.prob).all()
    assert (est.prob[0][interior] < 0.25).all()


def test_shift_confidence_does_not_depend_on_the_number_of_depths():
    images, K, T, _, valid = _scene(FRONTO, 4.0)
    for D in (16, 128):
        hyp = _hypotheses(D)
        shift = plane_sweep_depth(images, K, T, hyp)
        winner = plane_sweep_depth(images, K, T, hyp, PlaneSweepConfig(confidence="winner"))
        assert torch.equal(shift.depth, winner.depth)
        assert ((1 / shift.depth[0] - 0.25).abs()[valid] < 0.03).float().mean() > 0.98
        assert (shift.prob[0][valid] > 0.4).float().mean() > 0.95
        if D == 128:      # the hypothesis softmax spreads a clean peak over ~5 planes 0.1 px apart
            assert (winner.prob[0][valid] > 0.4).float().mean() < 0.05


def test_repeated_pattern_along_the_baseline_gives_low_confidence(monkeypatch):
    period_m = 4 * 4.0 / FOCAL                                    # 4 px at 4 m
    monkeypatch.setattr(sys.modules[__name__], "_texture", lambda X, Y: torch.stack(
        [torch.sin(2 * math.pi * X / period_m) + 0.3 * torch.sin(math.pi * Y / period_m)] * 3))
    images, K, T, _, valid = _scene(FRONTO, 4.0, num_src=1)    # one source, baseline along x
    est = plane_sweep_depth(images, K, T, _hypotheses(64))
    wrong = (1 / est.depth[0] - 0.25).abs()[valid] > 0.03
    assert wrong.float().mean() > 0.5                           # ambiguous indeed
    assert (est.prob[0][valid] > 0.4).float().mean() < 0.25


def test_best_k_ignores_occluded_views():
    hyp = _hypotheses(32)
    images, K, T, _, valid = _scene(FRONTO, 4.0, num_src=3)
    occluder = torch.zeros(H, W, dtype=torch.bool)
    occluder[8:40, 10:40] = True
    g = torch.Generator().manual_seed(1)
    hidden = valid.clone()        # reference pixels that sources 1 and 2 both see the occluder at
    for v in (1, 2):
        images[0, v][:, occluder] = torch.rand(3, int(occluder.sum()), generator=g) * 4.0
        warper = HomographyWarper(K[:, [0, v]], T[:, [0, v]], H, W, dtype=torch.float64)
        seen = warper(occluder[None, None, None].double(), torch.tensor([4.0], dtype=torch.float64))
        hidden &= seen[0, 0, 0] > 0
    assert hidden.sum() > 300
    correct = {}
    for aggregation in ("mean", "best_k"):
        est = plane_sweep_depth(images, K, T, hyp, PlaneSweepConfig(aggregation=aggregation, best_k=2))
        correct[aggregation] = ((1 / est.depth[0] - 0.25).abs() < 0.03)[hidden].float().mean()
    assert correct["best_k"] > 0.97
    assert correct["mean"] < correct["best_k"] - 0.03


def _largest_allocation_bytes(*args):
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        plane_sweep_depth(*args)
    return max(e.self_cpu_memory_usage for e in prof.events())


def test_memory_does_not_grow_with_the_number_of_depths():
    h, w = 12, 16
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, 3, 3, h, w, generator=g)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]], dtype=torch.float64).expand(1, 3, 3, 3)
    T = torch.eye(4, dtype=torch.float64).expand(1, 3, 4, 4).clone()
    T[0, 1, 0, 3], T[0, 2, 1, 3] = 0.1, -0.1

    def hyp(D):
        return DepthSampling(num_depths=D).hypotheses(torch.tensor([1.0]), torch.tensor([20.0]))

    few, many = (_largest_allocation_bytes(images, K, T, hyp(D)) for D in (10, 40))
    assert few == many                       # a (D, H, W) volume would make it grow 4x
    assert 0 < many < 40 * h * w * 4
    est = plane_sweep_depth(images, K, T, hyp(400))
    assert est.depth.shape == (1, h, w) and torch.isfinite(est.prob).all()
    assert (est.prob >= 0).all() and (est.prob <= 1).all()
    assert ((est.depth >= 1.0) & (est.depth <= 20.0)).all()


# --- brute force: the full (B, D, H, W) score volume from explicit window patches ---------------

def _normalise(images, grayscale):
    x = images.double()
    if grayscale:
        x = (0.299 * x[:, :, 0:1] + 0.587 * x[:, :, 1:2] + 0.114 * x[:, :, 2:3])
    mean = x.mean(dim=(-2, -1), keepdim=True)
    std = ((x - mean) ** 2).mean(dim=(-2, -1), keepdim=True).sqrt()
    return (x - mean) / (std + 1e-5)


def _patches(x, w):
    """(B, C, H, W) -> (B, C, w*w, H*W) window samples, zeros outside the image."""
    B, C = x.shape[:2]
    return F.unfold(x, w, padding=w // 2).view(B, C, w * w, -1)


def _brute_force_volume(images, K, T, hyp, cfg):
    x = _normalise(images, cfg.grayscale)
    B, V, C, h, w = x.shape
    win = cfg.window_px
    ref = _patches(x[:, 0], win)                                   # (B, C, w2, HW)
    ref_in = _patches(torch.ones_like(x[:, 0, :1]), win)           # (B, 1, w2, HW)
    warpers = [HomographyWarper(K[:, [0, n]], T[:, [0, n]], h, w, dtype=torch.float64)
               for n in range(1, V)]
    volume = []
    for d in hyp.unbind(1):
        views = []
        for n, warper in enumerate(warpers):
            src = warper(x[:, 1 + n:2 + n], d)[:, 0]
            m = warper(torch.ones_like(x[:, 1 + n:2 + n, :1]), d)[:, 0] > 1 - 1e-3
            s, m = _patches(src, win), _patches(m.double(), win) * ref_in
            count = m.sum(2)
            mr = (m * ref).sum(2) / count.clamp_min(1e-12)
            ms = (m * s).sum(2) / count.clamp_min(1e-12)
            cov = (m * (ref - mr[:, :, None]) * (s - ms[:, :, None])).sum(2) / count.clamp_min(1e-12)
            vr = (m * (ref - mr[:, :, None]) ** 2).sum(2) / count.clamp_min(1e-12)
            vs = (m * (s - ms[:, :, None]) ** 2).sum(2) / count.clamp_min(1e-12)
            cov, vr, vs = cov.sum(1), vr.sum(1), vs.sum(1)
            textured = (vr > C * cfg.min_window_std ** 2) & (vs > C * cfg.min_window_std ** 2)
            zncc = torch.where(textured, cov / (vr * vs).clamp_min(1e-300).sqrt(), torch.zeros_like(cov))
            usable = count[:, 0] >= cfg.min_inside_fraction * ref_in.sum(2)[:, 0] - 1e-6
            views.append(torch.where(usable, zncc, torch.full_like(zncc, -math.inf)))
        scores = torch.stack(views, 1).sort(dim=1, descending=True).values   # (B, N, HW)
        k = cfg.best_k if cfg.aggregation == "best_k" else V - 1
        top = scores[:, :k]
        finite = torch.isfinite(top)
        volume.append(torch.where(finite, top, 0).sum(1) / finite.sum(1).clamp_min(1))
    return torch.stack(volume, 1).view(B, -1, h, w)


def _brute_force_shift_px(K, T, hyp, h, w):
    """(B, D, H, W) source-pixel shift each hypothesis stands for, by finite differences of the
    warp: |du/dd| (fastest view) x the hypothesis' depth step (central, one-sided at the ends)."""
    warper = HomographyWarper(K, T, h, w, dtype=torch.float64)
    scale = torch.tensor([(w - 1) / 2, (h - 1) / 2], dtype=torch.float64)
    speeds = []
    for d in hyp.unbind(1):
        eps = 1e-5 * d
        du = (warper.sample_grid(d + eps) - warper.sample_grid(d - eps)) * scale   # (B, N, h, w, 2)
        speeds.append(du.norm(dim=-1).amax(1) / (2 * eps.view(-1, 1, 1)))
    step = torch.cat([hyp[:, 1:2] - hyp[:, :1], (hyp[:, 2:] - hyp[:, :-2]) / 2,
                      hyp[:, -1:] - hyp[:, -2:-1]], 1)
    return torch.stack(speeds, 1) * step[:, :, None, None]


def _brute_force_confidence(logits, widths, cfg):
    """Share of sum_j w_j e^l_j within the radius (in accumulated shift) of the arg-max."""
    best = logits.argmax(1, keepdim=True)
    if cfg.confidence == "winner":
        return torch.softmax(logits, 1).gather(1, best)[:, 0]
    position = torch.cumsum(torch.cat([torch.zeros_like(widths[:, :1]),
                                       (widths[:, 1:] + widths[:, :-1]) / 2], 1), 1)
    index = torch.arange(logits.shape[1]).view(1, -1, 1, 1)
    near = ((position - position.gather(1, best)).abs() <= cfg.confidence_radius_px) \
        & ((index - best).abs() <= cfg.confidence_max_steps)
    mass = widths * torch.exp(logits - logits.max(1, keepdim=True).values)
    return (mass * near).sum(1) / mass.sum(1)


def _brute_force_parabola(volume, hyp):
    D = volume.shape[1]
    best = volume.argmax(1, keepdim=True)
    c = volume.gather(1, best)
    left = volume.gather(1, (best - 1).clamp(0, D - 1))
    right = volume.gather(1, (best + 1).clamp(0, D - 1))
    curv = left - 2 * c + right
    ok = (best > 0) & (best < D - 1) & (curv < 0)
    offset = torch.where(ok, (left - right) / (2 * curv), 0.0).clamp(-0.5, 0.5)
    hyp = hyp[:, :, None, None].expand_as(volume)
    centre = hyp.gather(1, best)
    toward = torch.where(offset >= 0, hyp.gather(1, (best + 1).clamp(0, D - 1)),
                         hyp.gather(1, (best - 1).clamp(0, D - 1)))
    return (centre + offset.abs() * (toward - centre))[:, 0]


@pytest.mark.parametrize("cfg", [
    PlaneSweepConfig(),
    PlaneSweepConfig(window_px=5, aggregation="mean", grayscale=False, min_inside_fraction=0.6,
                     confidence="winner"),
    PlaneSweepConfig(window_px=3, best_k=1, min_window_std=0.3, confidence_radius_px=0.7,
                     confidence_max_steps=2, refinement="parabola"),
])
def test_streaming_equals_brute_force_volume(cfg):
    g = torch.Generator().manual_seed(3)
    B, V, h, w, D = 2, 4, 14, 18, 11
    smooth = F.avg_pool2d(torch.rand(B * V, 3, h, w, generator=g, dtype=torch.float64), 3, 1, 1)
    images = smooth.view(B, V, 3, h, w)
    images[1, :, :, :5, :6] = 0.3                                  # a flat patch: textureless
    K = torch.tensor([[22.0, 0, 8.5], [0, 22.0, 6.5], [0, 0, 1]], dtype=torch.float64).repeat(B, V, 1, 1)
    T = torch.eye(4, dtype=torch.float64).repeat(B, V, 1, 1)
    T[:, 1:, :3, 3] = torch.randn(B, V - 1, 3, generator=g, dtype=torch.float64) * 0.15
    T[1, 2, :3, :3] = _pose(4.0, (0, 0, 0))[:3, :3]
    hyp = torch.stack([torch.linspace(1.5, 6.0, D, dtype=torch.float64),
                       1 / torch.linspace(1 / 2.0, 1 / 4.0, D, dtype=torch.float64)])
    est = plane_sweep_depth(images, K, T, hyp, cfg)
    volume = _brute_force_volume(images, K, T, hyp, cfg)
    logits = volume / cfg.temperature
    if cfg.refinement == "parabola":
        expected = _brute_force_parabola(volume, hyp)
        assert torch.allclose(est.depth.double(), expected, rtol=1e-5)
        wta = hyp.gather(1, volume.argmax(1).view(B, -1)).view(B, h, w)
        assert (est.depth.double() - wta).abs().max() > 0.01            # it did move off the planes
    else:
        expected = hyp.gather(1, volume.argmax(1).view(B, -1)).view(B, h, w)
        assert torch.equal(est.depth, expected.float())
    confidence = _brute_force_confidence(logits, _brute_force_shift_px(K, T, hyp, h, w), cfg)
    assert torch.allclose(est.prob.double(), confidence, atol=1e-5)
    assert (volume != 0).float().mean() > 0.5          # the case exercises real scores
    assert confidence.std() > 0.1


def test_rejects_wrong_shapes_and_even_windows():
    with pytest.raises(ValueError, match="window_px"):
        PlaneSweepConfig(window_px=6)
    K, T = _rig()
    with pytest.raises(ValueError, match="depth_hypotheses"):
        plane_sweep_depth(torch.zeros(1, 3, 3, 8, 8), K, T, torch.ones(2, 4))
