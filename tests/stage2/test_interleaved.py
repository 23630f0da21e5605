"""The interleaved controller: Eq. 9–11 signs, decisions on synthetic key flow, a kinematic loop,
and the forward sign settled on the real renderer."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rephoto.errors import ConfigError, RenderError
from rephoto.geometry import Intrinsics, backproject, camera_pose_from_vehicle, frd_to_ned, project
from rephoto.stage2.interleaved import (
    Direction,
    InterleavedConfig,
    decide,
    direction_errors,
    fit_rotation,
    simulate_shift,
)

K = Intrinsics.from_hfov(640, 480, math.radians(60))
CENTER = (K.cx, K.cy)
TARGET_POS = np.array([0.0, 0.0, -2.0])


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    """200 world points (NED) 3–12 m north of the target camera, which looks north."""
    rng = np.random.default_rng(0)
    n = 200
    return np.c_[rng.uniform(3, 12, n), rng.uniform(-3, 3, n), rng.uniform(-4, 0, n)]


def key_flow(points, pos, yaw=0.0, gimbal=0.0, target_yaw=0.0) -> np.ndarray:
    a, _ = project(points, camera_pose_from_vehicle(TARGET_POS, target_yaw, 0.0), K)
    b, _ = project(points, camera_pose_from_vehicle(np.asarray(pos, float), yaw, gimbal), K)
    return np.c_[a, b]


# ---- Eq. 11 in isolation ------------------------------------------------------------------------


def test_simulate_shift_signs():
    kf = np.array([[0, 0, 400.0, 300.0], [0, 0, 200.0, 100.0]])
    c = np.array([320.0, 240.0])
    r0 = np.linalg.norm(kf[:, 2:] - c, axis=1)
    fwd = simulate_shift(kf, Direction.FORWARD, 5.0, c)
    back = simulate_shift(kf, Direction.BACKWARD, 5.0, c)
    np.testing.assert_allclose(np.linalg.norm(fwd - c, axis=1), r0 + 5.0)
    np.testing.assert_allclose(np.linalg.norm(back - c, axis=1), r0 - 5.0)
    # Eq. 11 as printed is the opposite
    printed = simulate_shift(kf, Direction.FORWARD, 5.0, c, forward_sign=-1.0)
    np.testing.assert_allclose(printed, back)
    np.testing.assert_allclose(simulate_shift(kf, Direction.RIGHT, 5.0, c) - kf[:, 2:], [[-5, 0]] * 2)
    np.testing.assert_allclose(simulate_shift(kf, Direction.LEFT, 5.0, c) - kf[:, 2:], [[5, 0]] * 2)
    np.testing.assert_allclose(simulate_shift(kf, Direction.UP, 5.0, c) - kf[:, 2:], [[0, 5]] * 2)
    np.testing.assert_allclose(simulate_shift(kf, Direction.DOWN, 5.0, c) - kf[:, 2:], [[0, -5]] * 2)


def test_point_at_centre_has_no_radial_move():
    kf = np.array([[1.0, 1.0, CENTER[0], CENTER[1]]])
    np.testing.assert_allclose(simulate_shift(kf, Direction.FORWARD, 3.0, CENTER), [CENTER])


def test_direction_unit_vectors():
    assert np.allclose(Direction.FORWARD.frd, [1, 0, 0]) and np.allclose(Direction.UP.frd, [0, 0, -1])
    assert np.allclose(Direction.RIGHT.frd, [0, 1, 0]) and np.allclose(Direction.DOWN.frd, [0, 0, 1])
    for d in Direction:
        assert np.allclose(d.frd_with_gimbal(0.0), d.frd)
    # gimbal pitched 30° down: forward along the optical axis goes down too (+z in FRD)
    v = Direction.FORWARD.frd_with_gimbal(math.radians(-30))
    np.testing.assert_allclose(v, [math.cos(math.radians(30)), 0, math.sin(math.radians(30))], atol=1e-12)


def test_config_validation_and_theta():
    assert InterleavedConfig().theta == 5.0
    assert InterleavedConfig(indoor=False).theta == 10.0
    assert InterleavedConfig(indoor=False, theta_px=7.0).theta == 7.0
    with pytest.raises(ConfigError, match="beta"):
        InterleavedConfig(beta=0.0)
    with pytest.raises(ConfigError, match="forward_sign"):
        InterleavedConfig(forward_sign=0.5)
    with pytest.raises(ValueError, match="N×4"):
        decide(np.zeros((5, 3)), InterleavedConfig(), CENTER)


def test_too_few_key_flows_fall_back():
    kf = np.array([[10.0, 10.0, 30.0, 10.0]])
    d = decide(kf, InterleavedConfig(), CENTER)
    assert d.kind == "rotate" and "only 1" in d.reason
    assert decide(np.zeros((0, 4)), InterleavedConfig(interleave=False), CENTER).kind == "stuck"


# ---- decisions on projected synthetic key flow -------------------------------------------------


@pytest.mark.parametrize(
    ("offset_ned", "expected"),
    [
        ((0.0, 0.3, 0.0), Direction.LEFT),  # current camera east (right) of the target: fly left
        ((0.0, -0.3, 0.0), Direction.RIGHT),
        ((0.0, 0.0, -0.3), Direction.DOWN),  # current camera above the target: fly down
        ((0.0, 0.0, 0.3), Direction.UP),
        ((-0.6, 0.0, 0.0), Direction.FORWARD),  # current camera behind the target: fly forward
        ((0.6, 0.0, 0.0), Direction.BACKWARD),
    ],
)
def test_decide_translation_offsets(points, offset_ned, expected):
    kf = key_flow(points, TARGET_POS + np.array(offset_ned))
    d = decide(kf, InterleavedConfig(), CENTER)
    assert d.kind == "translate", d.reason
    assert d.direction is expected
    assert d.best_error < d.e_kpa
    np.testing.assert_allclose(d.velocity_frd, 0.01 * d.e_kpa * expected.frd)
    # the rotation check does not mistake these offsets for a rotation
    dk = decide(kf, InterleavedConfig(), K=K)
    assert dk.kind == "translate" and dk.direction is expected, dk.reason


def test_printed_eq11_sign_flies_the_wrong_way(points):
    kf = key_flow(points, TARGET_POS + np.array([-0.6, 0.0, 0.0]))
    d = decide(kf, InterleavedConfig(forward_sign=-1.0), CENTER)
    assert d.direction is Direction.BACKWARD


def test_aligned_is_done(points):
    kf = key_flow(points, TARGET_POS + np.array([0.0, 0.01, 0.0]))
    d = decide(kf, InterleavedConfig(), CENTER)
    assert d.kind == "done" and d.e_kpa < 5.0
    assert np.all(d.velocity_frd == 0)
    # same flow, tighter per-target threshold: no longer done
    assert decide(kf, InterleavedConfig(theta_px=0.5), CENTER).kind == "translate"


def test_speed_is_beta_times_error_and_capped(points):
    kf = key_flow(points, TARGET_POS + np.array([0.0, 0.6, 0.0]))
    d = decide(kf, InterleavedConfig(), CENTER)
    assert np.linalg.norm(d.velocity_frd) == pytest.approx(0.01 * d.e_kpa)
    capped = decide(kf, InterleavedConfig(max_speed_m_s=0.2), CENTER)
    assert 0.01 * d.e_kpa > 0.2 and np.linalg.norm(capped.velocity_frd) == pytest.approx(0.2)


def test_yaw_offset_rotates_with_rotation_check(points):
    kf = key_flow(points, TARGET_POS, yaw=math.radians(4))
    _, resid, angle = fit_rotation(kf, K)
    assert resid < 1e-6 and angle == pytest.approx(math.radians(4), rel=1e-6)
    d = decide(kf, InterleavedConfig(), K=K)
    assert d.kind == "rotate", d.reason
    # right after a rotate step the check is skipped once (paper rule: sideways looks better)
    assert decide(kf, InterleavedConfig(), K=K, prev_kind="rotate").kind == "translate"
    # the translation-only ablation never rotates
    assert decide(kf, InterleavedConfig(interleave=False), K=K).kind == "translate"


def test_no_direction_helps_rotate_or_stuck():
    # a roll-like swirl about the centre: no shift or radial move lowers the mean distance (the
    # current points sit where their ray passes nearest the target, radius 100·cos 0.2)
    ang = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    cx, cy = CENTER
    tgt = np.c_[cx + 100 * np.cos(ang), cy + 100 * np.sin(ang)]
    r = 100 * math.cos(0.2)
    cur = np.c_[cx + r * np.cos(ang + 0.2), cy + r * np.sin(ang + 0.2)]
    kf = np.c_[tgt, cur]
    errs = direction_errors(kf, float(np.linalg.norm(cur - tgt, axis=1).mean()), InterleavedConfig(), CENTER)
    d = decide(kf, InterleavedConfig(), CENTER)
    assert min(errs.values()) >= d.e_kpa
    assert d.kind == "rotate"
    assert decide(kf, InterleavedConfig(interleave=False), CENTER).kind == "stuck"


# ---- closed loop on a kinematic vehicle ---------------------------------------------------------


def fly(points, pos, yaw, cfg, use_k, steps=200, noise_px=0.0):
    """Apply each commanded velocity for cfg.step_s; a rotate step sets yaw to the target's (an ideal
    Stage 1 rotation correction). With ``noise_px`` each step sees a random 60 % of the points with
    Gaussian noise on the current ends. Returns (E_kpa history, kinds)."""
    pos = np.asarray(pos, float)
    hist, kinds, prev = [], [], None
    rng = np.random.default_rng(1)
    for _ in range(steps):
        kf = key_flow(points, pos, yaw)
        if noise_px > 0:
            kf = kf[rng.random(len(kf)) < 0.6]
            kf[:, 2:] += rng.normal(0.0, noise_px, (len(kf), 2))
        d = decide(kf, cfg, CENTER, K=K if use_k else None, prev_kind=prev)
        hist.append(d.e_kpa)
        kinds.append(d.kind)
        if d.kind in ("done", "stuck"):
            break
        if d.kind == "translate":
            pos = pos + frd_to_ned(d.velocity_frd, yaw) * cfg.step_s
        else:
            yaw = 0.0
        prev = d.kind
    return hist, kinds


@pytest.mark.parametrize("use_k", [False, True])
def test_closed_loop_translation_converges(points, use_k):
    hist, kinds = fly(points, TARGET_POS + np.array([-0.4, 0.3, -0.3]), 0.0, InterleavedConfig(), use_k)
    assert kinds[-1] == "done" and hist[-1] < 5.0 and hist[0] > 20.0
    assert len(hist) < 60


def test_closed_loop_yaw_needs_rotation(points):
    yaw0 = math.radians(5)
    # translation only: slides sideways, then stalls above θ
    hist, kinds = fly(points, TARGET_POS, yaw0, InterleavedConfig(interleave=False), False)
    assert kinds[-1] == "stuck" and min(hist) > 5.0
    assert "rotate" not in kinds
    # interleaved, paper rule only: slides, stalls, rotates, slides back, done
    hist, kinds = fly(points, TARGET_POS, yaw0, InterleavedConfig(), False)
    assert kinds[-1] == "done" and hist[-1] < 5.0
    assert kinds.index("rotate") > 1 and kinds.count("translate") > 2
    # interleaved with the rotation check: rotates first
    hist, kinds = fly(points, TARGET_POS, yaw0, InterleavedConfig(), True)
    assert kinds[0] == "rotate" and kinds[-1] == "done" and len(kinds) <= 3


# ---- the forward sign on the real renderer ------------------------------------------------------


@pytest.fixture(scope="module")
def forward_pair():
    """Indoor viewpoint gauge_2 at 160×120 and the same after 0.3 m forward: (frames, poses, K)."""
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.sites import get_site

    try:
        site = get_site("indoor")
        vp = site.viewpoints["gauge_2"]
        k = Intrinsics.from_hfov(160, 120, math.radians(70))
        back = camera_pose_from_vehicle(np.array(vp.position_ned), vp.yaw, vp.gimbal_pitch)
        fwd_pos = np.array(vp.position_ned) + 0.3 * np.array([math.cos(vp.yaw), math.sin(vp.yaw), 0.0])
        fwd = camera_pose_from_vehicle(fwd_pos, vp.yaw, vp.gimbal_pitch)
        with Renderer(site, get_lighting("noon")) as r:
            fb, ff = r.render(back, k), r.render(fwd, k)
    except RenderError as e:  # no EGL here means no renderer test, not a failure
        pytest.skip(f"renderer unavailable: {e}")
    return fb, ff, back, fwd, k


def test_forward_moves_points_away_from_centre_rendered(forward_pair):
    fb, ff, back, fwd, k = forward_pair
    c = np.array([k.cx, k.cy])
    ys, xs = np.mgrid[2 : k.height - 2 : 4, 2 : k.width - 2 : 4]
    uv = np.c_[xs.ravel(), ys.ravel()].astype(float)
    z = fb.depth[ys.ravel(), xs.ravel()].astype(float)
    ok = np.isfinite(z)
    uv, z = uv[ok], z[ok]
    uv_f, _ = project(backproject(uv, z, back, k), fwd, k)
    far = np.linalg.norm(uv - c, axis=1) > 10
    r_back = np.linalg.norm(uv[far] - c, axis=1)
    r_fwd = np.linalg.norm(uv_f[far] - c, axis=1)
    assert far.sum() > 200
    assert np.mean(r_fwd > r_back) > 0.99  # moving forward pushes every point outward
    # the key flow "current = behind, target = forward" is answered with FORWARD (and by Eq. 11 as
    # printed with BACKWARD)
    kf = np.c_[uv_f, uv]
    assert decide(kf, InterleavedConfig(theta_px=0.5), K=k).direction is Direction.FORWARD
    assert decide(kf, InterleavedConfig(theta_px=0.5, forward_sign=-1.0), c).direction is Direction.BACKWARD

    # the same from SIFT matches on the rendered images (no depth used)
    sift = cv2.SIFT_create()
    gb, gf = (cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY) for f in (fb, ff))
    kb, db = sift.detectAndCompute(gb, None)
    kf_, df = sift.detectAndCompute(gf, None)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(db, df, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.75 * n.distance]
    pb = np.array([kb[m.queryIdx].pt for m in good])
    pf = np.array([kf_[m.trainIdx].pt for m in good])
    assert len(good) >= 10
    rb, rf = np.linalg.norm(pb - c, axis=1), np.linalg.norm(pf - c, axis=1)
    sel = rb > 10
    assert np.median(rf[sel] / rb[sel]) > 1.02
    kf_sift = np.c_[pf, pb]
    assert decide(kf_sift, InterleavedConfig(theta_px=0.5), c).direction is Direction.FORWARD


@pytest.mark.parametrize("use_k", [False, True])
def test_closed_loop_with_noisy_partial_key_flow(points, use_k):
    for cfg in (InterleavedConfig(), InterleavedConfig(interleave=False)):
        hist, kinds = fly(points, TARGET_POS, math.radians(5), cfg, use_k, noise_px=1.0)
        if cfg.interleave:
            assert kinds[-1] == "done" and hist[-1] < 5.0 and "rotate" in kinds
        else:
            assert kinds[-1] == "stuck" and min(hist) > 10.0
