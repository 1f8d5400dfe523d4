import numpy as np

from detection.raster import rasterizer
from detection.views import Camera

from conftest import cube_sphere, flip_faces


def test_raster_ids_and_back_face_flags():
    s = cube_sphere(4)
    r = rasterizer(128)
    face_of = r.upload_mesh("t", s)
    cam = Camera.looking_at_origin([0, 0, 1], 3.0, 128)
    img = r.render("t", cam, 1e-4)
    ids = img[:, 0]
    assert (ids > 0).sum() > 0.5 * np.pi * 64 ** 2 * 0.8 / 1.05 ** 2  # the disc of the sphere
    assert np.all(ids >= 0)  # a closed outward mesh shows no back face
    center = int(ids[64 * 128 + 64]) - 1
    face = face_of[center]
    n = s.face_normals()[face]
    assert n[2] > 0.9  # the center pixel sees the face looking at the camera
    # the distance channel is the distance from the eye to the sphere's front point
    assert abs(img[64 * 128 + 64, 1] - 2.0) < 0.02
    inv = flip_faces(s, np.arange(s.n_faces))
    r.upload_mesh("t", inv)
    ids2 = r.render("t", cam, 1e-4)[:, 0]
    assert np.array_equal(ids2 != 0, ids != 0) and np.all(ids2 <= 0)
    r.release_mesh("t")
