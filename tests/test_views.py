import numpy as np

from detection.views import Camera, cameras, fibonacci_sphere


def test_fibonacci_views_cover_the_sphere():
    v = fibonacci_sphere(48)
    assert np.allclose(np.linalg.norm(v, axis=1), 1)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    worst = np.degrees(np.arccos(np.clip((d @ v.T).max(axis=1), -1, 1))).max()
    # every direction lies within 23 degrees of a view (48 caps cannot cover below 16.6)
    assert worst < 23.0
    # near-uniform: no two views closer than 20 degrees, every hemisphere holds about half
    g = v @ v.T
    np.fill_diagonal(g, -1)
    assert np.degrees(np.arccos(g.max())) > 20.0
    for axis in np.eye(3):
        assert abs((v @ axis > 0).sum() - 24) <= 1


def test_camera_sees_whole_unit_sphere_and_rays_match_projection():
    cam = Camera.looking_at_origin([0.3, 0.5, -0.8], 3.0, 640, 1.05)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    clip = np.c_[p, np.ones(len(p))] @ cam.view_projection().T
    ndc = clip[:, :3] / clip[:, 3:]
    assert np.all(np.abs(ndc[:, :2]) < 1) and np.all(np.abs(ndc[:, 2]) < 1)
    # the ray through each point's pixel passes within a pixel of the point
    col = np.floor((ndc[:, 0] + 1) / 2 * 640).astype(int)
    row = np.floor((ndc[:, 1] + 1) / 2 * 640).astype(int)
    rays = cam.pixel_rays(row * 640 + col)
    to_p = p - cam.eye
    dist = np.linalg.norm(np.cross(to_p, rays), axis=1)
    pixel = 2 * cam.tan_half * np.linalg.norm(to_p, axis=1) / 640
    assert np.all(dist < pixel)
    center = cam.pixel_rays(np.array([320 * 640 + 320]))[0]
    assert np.dot(center, -cam.eye / np.linalg.norm(cam.eye)) > 0.99999


def test_cameras_count():
    assert len(cameras(48, 64, 3.0, 1.05)) == 48
