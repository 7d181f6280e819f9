"""StereoRig.from_projection_matrices and the calibration readers
(KITTI calib.txt variants, OpenCV FileStorage YAML/XML)."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from gtsam_rotfit.stereo import (
    CalibrationError,
    StereoRig,
    read_calibration,
    read_kitti_calib,
    read_opencv_calib,
    triangulate as _triangulate,
)

from helpers import kitti_sequence


def triangulate(*args, **kwargs):
    """The paper's first-order triangulation (the ML point r^): what these tests check."""
    kwargs.setdefault("second_order", False)
    return _triangulate(*args, **kwargs)


# KITTI odometry sequence 00, grey cameras (calib.txt as published)
K_KITTI = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
B_KITTI = 386.1448 / 718.856  # 0.5372 m
SIZE = (1241, 376)


def kitti_P(K=K_KITTI, b=B_KITTI):
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = np.hstack([K, K @ np.array([[-b], [0.0], [0.0]])])
    return P0, P1


def project(P, X):
    """Pixels of world points X (N, 3) by a 3x4 matrix, independent of Camera."""
    h = np.c_[X, np.ones(len(X))] @ P.T
    return h[:, :2] / h[:, 2:]


def scene_points(rng, n=60):
    """Points in front of the rig at depths 5-30 m inside KITTI's field of view."""
    z = rng.uniform(5.0, 30.0, n)
    x = rng.uniform(-0.7, 0.7, n) * z
    y = rng.uniform(-0.2, 0.2, n) * z
    return np.c_[x, y, z]


def line(label, P):
    nums = " ".join(f"{v:.12e}" for v in np.ravel(P))
    return nums if label is None else f"{label}: {nums}"


# ------------------------------------------------- from_projection_matrices
def test_from_projection_matrices_kitti_geometry():
    P0, P1 = kitti_P()
    rig = StereoRig.from_projection_matrices(P0, P1, SIZE)
    np.testing.assert_allclose(rig.camera1.t, 0.0, atol=0)
    np.testing.assert_allclose(rig.camera2.t, [B_KITTI, 0, 0], rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(rig.camera1.R, np.eye(3))
    assert rig.camera1.image_size == (1241.0, 376.0)
    assert rig.camera1.dist is None and rig.camera2.dist is None
    # the rig reproduces the matrices it was built from (round-off: ~1e-16 x |P| ~ 1e-13)
    Q0, Q1 = rig.projection_matrices()
    np.testing.assert_allclose(Q0, P0, rtol=0, atol=1e-12 * np.abs(P0).max())
    np.testing.assert_allclose(Q1, P1, rtol=0, atol=1e-12 * np.abs(P1).max())
    # any scale, also negative, is the same camera
    rig2 = StereoRig.from_projection_matrices(-2.5 * P0, 0.1 * P1)
    np.testing.assert_allclose(rig2.camera2.t, rig.camera2.t, rtol=1e-14)
    np.testing.assert_allclose(rig2.camera1.K, rig.camera1.K, rtol=1e-14)


def test_from_projection_matrices_triangulates_known_points():
    rng = np.random.default_rng(11)
    X = scene_points(rng)
    P0, P1 = kitti_P()
    rig = StereoRig.from_projection_matrices(P0, P1, SIZE)
    x1, x2 = project(P0, X), project(P1, X)
    sp = triangulate(rig, x1, x2, sigma=1.0)
    # noise-free pixels: the only error is the correction's stopping tolerance (1e-9 px)
    # and round-off, magnified by dZ/dd = Z^2 / (f b) <= 900 / 386 ~ 2.3 m per pixel
    np.testing.assert_allclose(sp.points, X, rtol=0, atol=1e-7)
    # with noise: rectified rows, so the optimal correction moves only y (to the mean
    # row) and the depth is exactly f b / disparity of the observed x
    x1n = x1 + rng.normal(0, 0.5, x1.shape)
    x2n = x2 + rng.normal(0, 0.5, x2.shape)
    sp = triangulate(rig, x1n, x2n, sigma=0.5)
    z = K_KITTI[0, 0] * B_KITTI / (x1n[:, 0] - x2n[:, 0])
    np.testing.assert_allclose(sp.points[:, 2], z, rtol=1e-9)
    np.testing.assert_allclose(sp.x1[:, 1], 0.5 * (x1n[:, 1] + x2n[:, 1]), rtol=0, atol=1e-7)
    # the depth variance is sigma^2 (dZ/dd)^2 * 2 (two x coordinates): Z^4 2 s^2 / (f b)^2
    var_z = 2 * 0.25 * sp.points[:, 2] ** 4 / (K_KITTI[0, 0] * B_KITTI) ** 2
    np.testing.assert_allclose(sp.covariances[:, 2, 2], var_z, rtol=1e-6)


def test_from_projection_matrices_colour_cameras_and_shifted_cx():
    # KITTI colour cameras: P2 = K [I | t2], P3 = K [I | t3] (both offset from camera 0)
    rng = np.random.default_rng(3)
    t2 = np.array([0.0598, -0.0003, 0.0027])
    t3 = np.array([-0.4731, 0.0020, 0.0031])
    P2 = np.hstack([K_KITTI, (K_KITTI @ t2)[:, None]])
    P3 = np.hstack([K_KITTI, (K_KITTI @ t3)[:, None]])
    rig = StereoRig.from_projection_matrices(P2, P3)
    np.testing.assert_allclose(rig.camera2.t, t2 - t3, rtol=1e-12)
    X = scene_points(rng)          # in camera 0's frame; the rig's world is camera 2's: X + t2
    sp = triangulate(rig, project(P2, X), project(P3, X))
    np.testing.assert_allclose(sp.points, X + t2, rtol=0, atol=1e-7)
    # stereoRectify without CALIB_ZERO_DISPARITY: cx differs between the cameras
    K2 = K_KITTI.copy()
    K2[0, 2] += 40.0
    P0, _ = kitti_P()
    P1 = np.hstack([K2, K2 @ np.array([[-B_KITTI], [0.0], [0.0]])])
    rig = StereoRig.from_projection_matrices(P0, P1)
    assert rig.camera2.K[0, 2] == pytest.approx(K_KITTI[0, 2] + 40.0)
    sp = triangulate(rig, project(P0, X), project(P1, X))
    np.testing.assert_allclose(sp.points, X, rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda P0, P1: (P0, np.hstack([cv2.Rodrigues(np.array([0.0, 0.05, 0.0]))[0] @ K_KITTI, P1[:, 3:]])),
         "rectified camera"),
        (lambda P0, P1: (P0, P1 * np.array([[1.0], [1.01], [1.0]])), "same fx, skew, fy and cy"),
        (lambda P0, P1: (P0, np.hstack([K_KITTI, (K_KITTI @ np.array([0.0, -0.5, 0.0]))[:, None]])),
         "horizontal baseline"),
        (lambda P0, P1: (P1, P0), "swap P1 and P2"),
        (lambda P0, P1: (P0, P0), "horizontal baseline"),
        (lambda P0, P1: (P0[:, :3], P1), r"shape \(3, 4\)"),
        (lambda P0, P1: (P0, np.where(np.eye(3, 4) > 0, np.nan, P1)), "finite"),
    ],
)
def test_from_projection_matrices_rejects(make, match):
    with pytest.raises(ValueError, match=match):
        StereoRig.from_projection_matrices(*make(*kitti_P()))


# ------------------------------------------------------------ KITTI files
def test_read_kitti_calib_labelled_unlabelled_and_raw(tmp_path):
    P0, P1 = kitti_P()
    want = StereoRig.from_projection_matrices(P0, P1)
    lab = tmp_path / "calib.txt"
    lab.write_text("\n".join([line("P0", P0), line("P1", P1), line("P2", P0), line("P3", P1),
                              line("Tr", np.eye(3, 4))]) + "\n")
    unl = tmp_path / "calib_unlabelled.txt"
    unl.write_text(line(None, P0) + "\n" + line(None, P1))   # no final newline, as in the snippets
    raw = tmp_path / "calib_cam_to_cam.txt"
    raw.write_text("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
                   f"S_rect_00: 1.242000e+03 3.750000e+02\n{line('P_rect_00', P0)}\n{line('P_rect_01', P1)}\n")
    for p in (lab, unl, raw):
        for reader in (read_kitti_calib, read_calibration):
            rig = reader(p)
            np.testing.assert_allclose(rig.camera1.K, want.camera1.K, rtol=1e-12)
            np.testing.assert_allclose(rig.camera2.t, want.camera2.t, rtol=1e-12)
    assert read_kitti_calib(raw).camera1.image_size == (1242.0, 375.0)
    assert read_kitti_calib(lab, image_size=SIZE).camera2.image_size == (1241.0, 376.0)
    colour = read_kitti_calib(lab, cameras=("P2", "P3"))
    np.testing.assert_allclose(colour.camera2.t, want.camera2.t, rtol=1e-12)


def test_read_kitti_calib_real_snippet():
    p = kitti_sequence("KITTI_sequence_1") / "calib.txt"
    rig = read_calibration(p)
    assert rig.baseline == pytest.approx(3.798145e02 / 7.070912e02, rel=1e-9)
    assert rig.camera1.K[0, 0] == pytest.approx(707.0912)


@pytest.mark.parametrize(
    "text, match",
    [
        ("P2: " + " ".join(["1"] * 12) + "\nP3: " + " ".join(["1"] * 12) + "\n",
         r"expected the projection matrices 'P0:' and 'P1:'.*missing 'P0', 'P1'; found labels P2, P3"),
        (line(None, kitti_P()[0]) + "\n", r"two lines of 12 numbers\), got 1 line"),
        ("P0: 1 2 3\nP1: " + " ".join(["1"] * 12), r"line 1: expected 12 numbers .* after 'P0:', got 3"),
        ("P0: " + " ".join(["x"] * 12) + "\nP1: " + " ".join(["1"] * 12), r"line 1: expected numbers for 'P0'"),
        ("", r"got 0 line"),
    ],
)
def test_read_kitti_calib_errors(tmp_path, text, match):
    p = tmp_path / "calib.txt"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match) as info:
        read_calibration(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


def test_read_calibration_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        read_calibration(tmp_path / "nope.txt")
    with pytest.raises(CalibrationError, match="a folder"):
        read_calibration(tmp_path)


# ----------------------------------------------------------- OpenCV files
@pytest.fixture(scope="module")
def opencv_calibration():
    """A stereoCalibrate-like calibration and its stereoRectify outputs."""
    K1 = np.array([[700.0, 0.0, 320.0], [0.0, 702.0, 240.0], [0.0, 0.0, 1.0]])
    K2 = np.array([[705.0, 0.0, 318.0], [0.0, 704.0, 243.0], [0.0, 0.0, 1.0]])
    D1 = np.array([[-0.28, 0.07, 1e-4, -2e-4, 0.0]])
    D2 = np.array([[-0.27, 0.06, -1e-4, 1e-4, 0.0]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    T = np.array([[-0.12], [0.002], [0.001]])          # x2 = R x1 + T: camera 2 at +x (right)
    size = (640, 480)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return dict(K1=K1, K2=K2, D1=D1, D2=D2, R=R, T=T, size=size, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q)


def write_fs(path, items: dict):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in items.items():
        fs.write(k, v)
    fs.release()


@pytest.mark.parametrize("suffix, names", [(".yml", ("M1", "M2")), (".xml", ("K1", "K2")), (".yaml", ("M1", "M2"))])
def test_read_opencv_calib_raw_and_rectified(tmp_path, opencv_calibration, suffix, names):
    c = opencv_calibration
    p = tmp_path / f"stereo{suffix}"
    items = {names[0]: c["K1"], "D1": c["D1"], names[1]: c["K2"], "D2": c["D2"], "R": c["R"], "T": c["T"],
             "R1": c["R1"], "R2": c["R2"], "P1": c["P1"], "P2": c["P2"], "Q": c["Q"]}
    write_fs(p, items)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_APPEND)
    fs.write("image_width", c["size"][0])
    fs.write("image_height", c["size"][1])
    fs.release()

    # raw rig: distortion kept, camera 2 at -R^T T, orientation R^T
    raw = read_opencv_calib(p, rectified=False)
    np.testing.assert_allclose(raw.camera1.K, c["K1"], rtol=1e-15)
    np.testing.assert_allclose(raw.camera2.dist, c["D2"].ravel(), rtol=1e-15)
    np.testing.assert_allclose(raw.camera2.t, -c["R"].T @ c["T"].ravel(), rtol=1e-12)
    assert raw.camera1.image_size == (640.0, 480.0)
    # the rig reads R, T as OpenCV means them: raw distorted pixels of known points triangulate back
    rng = np.random.default_rng(5)
    X = scene_points(rng, 40) * np.array([0.5, 1.5, 1.0])
    x1 = cv2.projectPoints(X, np.zeros(3), np.zeros(3), c["K1"], c["D1"])[0].reshape(-1, 2)
    x2 = cv2.projectPoints(X, cv2.Rodrigues(c["R"])[0], c["T"], c["K2"], c["D2"])[0].reshape(-1, 2)
    sp = triangulate(raw, x1, x2)
    # exact pixels; undistortion iterated to 1e-12 px, depth magnification Z^2/(f b) <= 900/84 ~ 11 m/px
    np.testing.assert_allclose(sp.points, X, rtol=0, atol=1e-6)

    # default: the rectified rig from P1, P2 -- the frame of rectified camera 1, R1 X
    rect = read_calibration(p)
    assert rect.camera1.dist is None
    np.testing.assert_allclose(rect.baseline, np.linalg.norm(c["T"]), rtol=1e-9)
    Xr = X @ c["R1"].T
    sp = triangulate(rect, project(c["P1"], Xr), project(c["P2"], Xr))
    np.testing.assert_allclose(sp.points, Xr, rtol=0, atol=1e-6)


def test_read_opencv_calib_image_size_and_rvec(tmp_path, opencv_calibration):
    c = opencv_calibration
    p = tmp_path / "calib.yml"
    write_fs(p, {"M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"],
                 "R": cv2.Rodrigues(c["R"])[0], "T": c["T"], "image_size": np.array([[640], [480]])})
    rig = read_opencv_calib(p)   # no P1/P2: the raw rig; R as a rotation vector
    np.testing.assert_allclose(rig.camera2.R, c["R"].T, atol=1e-12)
    assert rig.camera2.image_size == (640.0, 480.0)


@pytest.mark.parametrize(
    "drop, kwargs, match",
    [
        ("T", {}, r"expected the key 'T' \(translation .*\), missing; found keys M1, D1, M2, D2, R"),
        ("M2", {}, r"expected the key 'M2' or 'K2' or 'cameraMatrix2' .* found keys M1, D1, D2, R, T"),
        ("D1", {}, r"expected the key 'D1' or 'distCoeffs1'"),
        (None, {"rectified": True}, r"expected the key 'P1' \(projection matrix of rectified camera 1"),
    ],
)
def test_read_opencv_calib_missing_key(tmp_path, opencv_calibration, drop, kwargs, match):
    c = opencv_calibration
    items = {"M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"], "R": c["R"], "T": c["T"]}
    items.pop(drop, None)
    p = tmp_path / "calib.yml"
    write_fs(p, items)
    with pytest.raises(CalibrationError, match=match) as info:
        read_calibration(p, **kwargs)
    assert "\n" not in str(info.value)


def test_read_opencv_calib_parse_error(tmp_path):
    p = tmp_path / "broken.yml"
    p.write_text("%YAML:1.0\n---\nM1: [1, 2\n")
    with pytest.raises(CalibrationError, match=r"parse error: line 3"):
        read_calibration(p)
    p = tmp_path / "calib.xml"
    p.write_text("<?xml version=\"1.0\"?>\n<opencv_storage>\n<M1>1 2</M2>\n")
    with pytest.raises(CalibrationError, match=r"FileStorage"):
        read_calibration(p)


def test_read_opencv_calib_hand_written_yaml(tmp_path):
    """OpenCV 4's '%YAML:1.0' header, plain lists for the size, D and T."""
    mat = "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {} ]\n"
    K = "700., 0., 320., 0., 700., 240., 0., 0., 1."
    p = tmp_path / "stereo.yaml"
    p.write_text("%YAML:1.0\n---\nimage_size: [ 640, 480 ]\n"
                 f"M1: {mat.format(K)}D1: [ 0.1, 0.0, 0.0, 0.0, 0.0 ]\n"
                 f"M2: {mat.format(K)}D2: [ 0.0, 0.0, 0.0, 0.0, 0.0 ]\n"
                 f"R: {mat.format('1., 0., 0., 0., 1., 0., 0., 0., 1.')}T: [ -0.12, 0., 0. ]\n")
    rig = read_calibration(p)
    assert rig.camera1.image_size == (640.0, 480.0)
    np.testing.assert_array_equal(rig.camera1.dist, [0.1, 0, 0, 0, 0])
    assert rig.camera2.dist is None                     # all zeros: an ideal pinhole
    np.testing.assert_allclose(rig.camera2.t, [0.12, 0, 0], rtol=1e-15)
