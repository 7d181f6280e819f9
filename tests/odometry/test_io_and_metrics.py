"""Odometry input and evaluation: trajectory files, metrics (against evo
and an independent solve), sequences on disk, the synthetic renderer, the plot."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gtsam_rotfit.core.rotation import expmap
from gtsam_rotfit.odometry import synthetic as syn
from gtsam_rotfit.odometry.metrics import (
    absolute_trajectory_error,
    relative_pose_error,
    rotation_angle_deg,
    umeyama_alignment,
)
from gtsam_rotfit.odometry.sequence import SequenceError, open_sequence
from gtsam_rotfit.odometry.trajectory import (
    TrajectoryError,
    check_length,
    read_kitti_poses,
    read_trajectory,
    read_tum,
    write_kitti_poses,
    write_tum,
)
from gtsam_rotfit.stereo import CalibrationError

try:  # the optional extra: pip install 'gtsam_rotfit[evo]'
    from evo.core import metrics as evo_metrics
    from evo.core import trajectory as evo_trajectory
    from evo.tools import file_interface as evo_files
except ImportError:  # pragma: no cover - depends on the environment
    evo_metrics = None

needs_evo = pytest.mark.skipif(evo_metrics is None, reason="evo is not installed (pip install 'gtsam_rotfit[evo]')")


def random_trajectory(rng, n=30, step=1.0):
    """Camera-to-world poses, first the identity, random smooth motion."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(1, n):
        d = np.eye(4)
        d[:3, :3] = expmap(np.radians(3.0) * rng.standard_normal(3))
        d[:3, 3] = rng.normal(0, 0.2, 3) + [0, 0, step]
        T[k] = T[k - 1] @ d
    return T


def compose_error(rng, Q, rot_deg, trans):
    """Estimate whose every frame-to-frame motion is the reference's times a known error E_i."""
    P = Q.copy()
    E = []
    for k in range(1, len(Q)):
        e = np.eye(4)
        axis = rng.standard_normal(3)
        e[:3, :3] = expmap(np.radians(rot_deg[k - 1]) * axis / np.linalg.norm(axis))
        u = rng.standard_normal(3)
        e[:3, 3] = trans[k - 1] * u / np.linalg.norm(u)
        P[k] = P[k - 1] @ (np.linalg.inv(Q[k - 1]) @ Q[k]) @ e
        E.append(e)
    return P, np.array(E)


# ---------------------------------------------------------- trajectory files
def test_kitti_and_tum_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    T = random_trajectory(rng)
    pk = write_kitti_poses(tmp_path / "traj.txt", T)
    lines = pk.read_text().splitlines()
    assert len(lines) == len(T) and all(len(s.split()) == 12 for s in lines)
    # 13 significant digits written (%.12e): relative round-off 5e-13 of |entries| <= ~30 m
    np.testing.assert_allclose(read_kitti_poses(pk), T, rtol=0, atol=1e-11)
    stamps = 0.1 * np.arange(len(T)) + 1e3
    pt = write_tum(tmp_path / "traj.tum", T, stamps)
    t2, T2 = read_tum(pt)
    np.testing.assert_allclose(t2, stamps, rtol=1e-12)
    # the quaternion written to 13 digits and re-normalized: ~1e-12 in R
    np.testing.assert_allclose(T2, T, rtol=0, atol=1e-11)
    np.testing.assert_allclose(read_trajectory(pt), T, atol=1e-11)
    np.testing.assert_allclose(read_trajectory(pk), T, atol=1e-11)


@needs_evo
def test_files_read_by_evo(tmp_path):
    rng = np.random.default_rng(2)
    T = random_trajectory(rng)
    pk = write_kitti_poses(tmp_path / "traj.txt", T)
    path = evo_files.read_kitti_poses_file(str(pk))
    np.testing.assert_allclose(np.array(path.poses_se3), T, rtol=0, atol=1e-11)
    stamps = 0.1 * np.arange(len(T))
    pt = write_tum(tmp_path / "traj.tum", T, stamps)
    traj = evo_files.read_tum_trajectory_file(str(pt))
    np.testing.assert_allclose(traj.timestamps, stamps, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(traj.poses_se3), T, rtol=0, atol=1e-11)
    # and evo's own KITTI file reads back with ours
    evo_files.write_kitti_poses_file(str(tmp_path / "evo.txt"), path)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "evo.txt"), T, atol=1e-8)


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", r":1: expected 12 numbers .*got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 x 0\n", r":2: expected 12 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0\n", r":1: expected a rotation matrix"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", r":1: expected a rotation matrix"),
        ("# only a comment\n\n", r"empty file"),
        ("1 0 0 0 0 1 0 0 0 0 1 nan\n", r"expected finite numbers"),
    ],
)
def test_kitti_read_errors(tmp_path, text, match):
    p = tmp_path / "poses.txt"
    p.write_text(text)
    with pytest.raises(TrajectoryError, match=match) as info:
        read_kitti_poses(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_tum_read_errors_and_length(tmp_path):
    p = tmp_path / "t.tum"
    p.write_text("0 1 2 3 0 0 0 0\n")
    with pytest.raises(TrajectoryError, match=r":1: expected a non-zero quaternion"):
        read_tum(p)
    with pytest.raises(TrajectoryError, match="no such file"):
        read_kitti_poses(tmp_path / "missing.txt")
    with pytest.raises(TrajectoryError, match=r"gt.txt: expected 51 poses in the ground truth, one per frame of the sequence, got 50"):
        check_length(np.zeros((50, 4, 4)), 51, "gt.txt")
    with pytest.raises(ValueError, match=r"last row \(0, 0, 0, 1\)"):
        write_kitti_poses(tmp_path / "x.txt", np.zeros((3, 4, 4)))


# ------------------------------------------------------------------ metrics
def test_rpe_recovers_known_errors():
    rng = np.random.default_rng(3)
    Q = random_trajectory(rng, 40)
    rot = rng.uniform(0.01, 2.0, 39)
    trans = rng.uniform(0.001, 0.3, 39)
    P, _ = compose_error(rng, Q, rot, trans)
    rpe = relative_pose_error(P, Q)
    # E_i = (Q_i^-1 Q_j)^-1 P_i^-1 P_j is exactly the error composed in: round-off only
    np.testing.assert_allclose(rpe.rotation_deg, rot, rtol=1e-9)
    np.testing.assert_allclose(rpe.translation, trans, rtol=1e-9)
    assert rpe.rotation_rms_deg == pytest.approx(np.sqrt(np.mean(rot**2)), rel=1e-9)
    # invariant to the world frames of either trajectory
    G = np.eye(4)
    G[:3, :3] = expmap([0.3, -1.0, 2.0])
    G[:3, 3] = [5.0, -2.0, 7.0]
    rpe2 = relative_pose_error(G @ P, Q)
    np.testing.assert_allclose(rpe2.translation, trans, rtol=1e-9)
    with pytest.raises(ValueError, match="as many reference poses"):
        relative_pose_error(P[:-1], Q)


def test_rotation_angle_small_and_large():
    for a in (1e-9, 1e-4, 0.5, 3.1):
        R = expmap([0.0, a, 0.0])
        assert rotation_angle_deg(R) == pytest.approx(np.degrees(a), rel=1e-7)


def test_ate_alignment_against_independent_solve():
    rng = np.random.default_rng(4)
    Q = random_trajectory(rng, 30)
    P = Q.copy()
    P[:, :3, 3] += rng.normal(0, 0.1, (30, 3))
    G = np.eye(4)
    G[:3, :3] = expmap([0.2, 0.5, -0.4])
    G[:3, 3] = [1.0, 2.0, -3.0]
    P = np.linalg.inv(G) @ P                 # an estimate in another world frame
    ate = absolute_trajectory_error(P, Q)

    def res(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return (Q[:, :3, 3] - (P[:, :3, 3] @ R.T + x[3:])).ravel()

    sol = least_squares(res, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    rms_ls = np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 3) ** 2, axis=1)))
    # the closed form is the global minimum: equal to the iterative solve's (to its tolerance)
    assert ate.rms == pytest.approx(rms_ls, rel=1e-9)
    np.testing.assert_allclose(ate.rotation, Rotation.from_rotvec(sol.x[:3]).as_matrix(), atol=1e-7)
    # RMS of 3-D Gaussian noise 0.1 per axis, 30 points minus the 6 dof of the fit
    assert 0.1 * np.sqrt(3 * 24 / 30) * 0.7 < ate.rms < 0.1 * np.sqrt(3) * 1.3
    # umeyama with scale recovers a similarity exactly
    x = rng.normal(size=(20, 3))
    y = 2.5 * x @ G[:3, :3].T + G[:3, 3]
    R, t, s = umeyama_alignment(x, y, with_scale=True)
    np.testing.assert_allclose(R, G[:3, :3], atol=1e-12)
    assert s == pytest.approx(2.5, rel=1e-12)
    assert absolute_trajectory_error(P, Q, align=False).rms > 1.0


@needs_evo
def test_metrics_equal_evo():
    rng = np.random.default_rng(5)
    Q = random_trajectory(rng, 40)
    P, _ = compose_error(rng, Q, rng.uniform(0.01, 1.0, 39), rng.uniform(0.001, 0.2, 39))
    ref = evo_trajectory.PosePath3D(poses_se3=list(Q))
    est = evo_trajectory.PosePath3D(poses_se3=list(P))
    ours = relative_pose_error(P, Q)
    for relation, value in ((evo_metrics.PoseRelation.translation_part, ours.translation_rms),
                            (evo_metrics.PoseRelation.rotation_angle_deg, ours.rotation_rms_deg)):
        m = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames)
        m.process_data((ref, est))
        assert m.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(value, rel=1e-9)
    est.align(ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(
        absolute_trajectory_error(P, Q).rms, rel=1e-9)


# --------------------------------------------------------------- synthetic
@pytest.fixture(scope="module")
def small_sequence():
    rng = np.random.default_rng(7)
    scene = syn.street_scene(rng, texture_size=256, texel=0.1)
    rig = syn.kitti_like_rig((160, 120))
    poses = syn.forward_trajectory(4, rng=rng)
    return syn.render_sequence(scene, rig, poses, noise_sigma=1.0, rng=rng)


def test_synthetic_is_deterministic(small_sequence):
    rng = np.random.default_rng(7)
    scene = syn.street_scene(rng, texture_size=256, texel=0.1)
    poses = syn.forward_trajectory(4, rng=rng)
    again = syn.render_sequence(scene, small_sequence.rig, poses, noise_sigma=1.0, rng=rng)
    np.testing.assert_array_equal(again.left, small_sequence.left)
    np.testing.assert_array_equal(again.right, small_sequence.right)
    np.testing.assert_array_equal(again.poses, small_sequence.poses)
    with pytest.raises(ValueError, match="numpy.random.Generator"):
        syn.street_scene(7)


def test_synthetic_ground_depth_analytic():
    rng = np.random.default_rng(0)
    scene = syn.street_scene(rng, texture_size=64, texel=0.5)
    rig = syn.kitti_like_rig((160, 120))
    K = rig.camera1.K
    _, depth = syn.render_view(scene, K, np.eye(4), (160, 120), supersample=1)
    # bottom rows at the centre column see the ground y = 1.65: Z = h f / (v - cy)
    v = np.arange(110, 120)
    np.testing.assert_allclose(depth[v, 80], 1.65 * K[1, 1] / (v - K[1, 2]), rtol=1e-5)  # float32 depth
    # the centre pixel sees the facade at z = 32
    assert depth[60, 80] == pytest.approx(32.0, rel=1e-6)


def _bilinear(img, x, y):
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    a, b = x - x0, y - y0
    I = img.astype(float)
    return ((1 - a) * (1 - b) * I[y0, x0] + a * (1 - b) * I[y0, x0 + 1]
            + (1 - a) * b * I[y0 + 1, x0] + a * b * I[y0 + 1, x0 + 1])


def _best_shift(img, x, y, ref, direction):
    """Sub-pixel shift along ``direction`` (2, M) of the sampling points that matches ``ref``
    best: the vertex of a parabola through the mean squared differences of a 0.05 px scan."""
    shifts = np.linspace(-0.3, 0.3, 13)
    h, w = img.shape
    mse = []
    for d in shifts:
        xs, ys = x + d * direction[0], y + d * direction[1]
        ok = (xs > 1) & (xs < w - 2) & (ys > 1) & (ys < h - 2)
        mse.append(np.mean((_bilinear(img, xs[ok], ys[ok]) - ref[ok]) ** 2))
    k = int(np.argmin(mse))
    assert 2 <= k <= len(shifts) - 3, mse                 # a minimum inside the scan
    a, b, _ = np.polyfit(shifts[k - 2:k + 3], mse[k - 2:k + 3], 2)
    return -b / (2 * a), mse[6]


def test_synthetic_images_follow_the_geometry(small_sequence):
    """Left pixels moved by their true disparity (right image) and by the true motion
    (next left image) land on the same texture: the best extra shift, in x, in y and
    radially (the direction of the forward motion's flow), is zero to 0.02 px, and the
    photometric error there is far below that of unrelated pixels."""
    s = small_sequence
    K, b = s.rig.camera1.K, s.rig.baseline
    h, w = s.left.shape[1:]
    ys, xs = np.mgrid[10:h - 10, 10:w - 10]
    Z = s.depth[0][ys, xs].astype(float).ravel()
    I0 = s.left[0][ys, xs].astype(float).ravel()
    xs, ys = xs.ravel().astype(float), ys.ravel().astype(float)
    xr = xs - K[0, 0] * b / Z                               # rectified: the same row, x - f b / Z
    # next frame: X = Z K^-1 (x, y, 1) in camera 0 -> camera 1 coordinates T1^-1 T0 X
    X = (np.linalg.inv(K) @ np.stack([xs, ys, np.ones(xs.size)])) * Z
    T = np.linalg.inv(s.poses[1]) @ s.poses[0]
    u = K @ (T[:3, :3] @ X + T[:3, 3:])
    u = u[:2] / u[2]
    radial = (u - K[:2, 2:3]) / np.linalg.norm(u - K[:2, 2:3], axis=0)
    ex, ey = np.array([[1.0], [0.0]]), np.array([[0.0], [1.0]])
    shuffled = np.mean((np.roll(I0, 7919) - I0) ** 2)
    for label, img, x, y, dirs in (("stereo", s.right[0], xr, ys, (ex, ey)),
                                   ("motion", s.left[1], u[0], u[1], (ex, ey, radial))):
        for d in dirs:
            shift, mse0 = _best_shift(img, x, y, I0, np.broadcast_to(d, (2, x.size)))
            # a 1 % error of the baseline or of the forward step moves the best match by
            # 0.036 px (stereo, x) and 0.027 px (motion, radial) here; measured: |shift| <= 0.005 px
            assert abs(shift) < 0.02, (label, shift)
            # at zero shift: image noise (1 grey level each), rounding and the bilinear
            # interpolation of a texture with 4-pixel wavelengths; unrelated pixels ~10x more
            assert mse0 < shuffled / 10, (label, mse0, shuffled)


def test_write_and_open_kitti_layouts(tmp_path, small_sequence):
    s = small_sequence
    root = syn.write_kitti_sequence(tmp_path / "seq", s)
    seq = open_sequence(root)
    assert len(seq) == 4 and seq.left[0].parent.name == "image_0"
    left, right = seq[2]
    np.testing.assert_array_equal(left, s.left[2])
    np.testing.assert_array_equal(right, s.right[2])
    assert seq.image_size == (160, 120)
    np.testing.assert_allclose(seq.rig.camera2.t, s.rig.camera2.t, rtol=1e-12)
    np.testing.assert_allclose(seq.ground_truth(), s.poses, atol=1e-11)
    np.testing.assert_allclose(seq.timestamps(), [0.0, 0.1, 0.2, 0.3])
    frames = list(seq)
    assert len(frames) == 4 and frames[3][0].dtype == np.uint8
    # the image_l / image_r variant with the unlabelled calib.txt, and explicit folders
    root2 = syn.write_kitti_sequence(tmp_path / "seq2", s, layout="image_l", labelled=False)
    seq2 = open_sequence(root2)
    assert seq2.left[0].parent.name == "image_l"
    np.testing.assert_allclose(seq2.rig.camera2.t, seq.rig.camera2.t, rtol=1e-12)
    seq3 = open_sequence(left=root2 / "image_l", right=root2 / "image_r", calib=root / "calib.txt")
    assert len(seq3) == 4 and seq3.root is None and seq3.ground_truth() is None
    np.testing.assert_array_equal(seq3[1][1], s.right[1])


def test_sequence_natural_order(tmp_path, small_sequence):
    s = small_sequence
    for side, frames in (("image_0", s.left), ("image_1", s.right)):
        (tmp_path / side).mkdir()
        for k, name in enumerate(["f2.png", "f10.png", "f1.png", "f3.png"]):
            cv2.imwrite(str(tmp_path / side / name), frames[k])
    syn.write_kitti_sequence(tmp_path / "tmp", s)
    shutil.copy(tmp_path / "tmp" / "calib.txt", tmp_path / "calib.txt")
    seq = open_sequence(tmp_path)
    assert [p.name for p in seq.left] == ["f1.png", "f2.png", "f3.png", "f10.png"]


@pytest.fixture
def seq_dir(tmp_path, small_sequence):
    return syn.write_kitti_sequence(tmp_path / "seq", small_sequence)


def _bad_inputs():
    def missing_folder(root):
        shutil.rmtree(root / "image_1")
        return dict(path=root), SequenceError, r"image_1: expected the folder of the right images, got no such folder"

    def no_layout(root):
        shutil.rmtree(root / "image_1")
        shutil.rmtree(root / "image_0")
        return dict(path=root), SequenceError, r"expected the image folders image_0/ and image_1/ or image_l/ and image_r/"

    def unequal(root):
        (root / "image_1" / "000003.png").unlink()
        return dict(path=root), SequenceError, r"expected as many right images as left images, got 4 in .*image_0 and 3 in .*image_1"

    def no_calib(root):
        (root / "calib.txt").unlink()
        return dict(path=root), SequenceError, r"calib.txt: expected the calibration file, got no such file"

    def calib_key(root):
        text = (root / "calib.txt").read_text().splitlines()
        (root / "calib.txt").write_text("\n".join(t for t in text if not t.startswith("P1:")))
        return dict(path=root), CalibrationError, r"missing 'P1'; found labels P0, P2, P3, Tr"

    def not_folder(root):
        return dict(path=root / "calib.txt"), SequenceError, r"expected a sequence folder .*got a file"

    def only_left(root):
        return dict(left=root / "image_0"), SequenceError, r"got only left"

    def raw_calibration(root):
        fs = cv2.FileStorage(str(root / "raw.yml"), cv2.FILE_STORAGE_WRITE)
        for k, v in dict(M1=np.diag([300.0, 300.0, 1.0]), D1=np.array([0.1, 0, 0, 0, 0]), M2=np.diag([300.0, 300.0, 1.0]),
                         D2=np.zeros(5), R=np.eye(3), T=np.array([-0.5, 0.0, 0.0])).items():
            fs.write(k, v)
        fs.release()
        return dict(path=root, calib=root / "raw.yml"), SequenceError, r"expected a rectified .*got distortion coefficients"

    return [missing_folder, no_layout, unequal, no_calib, calib_key, not_folder, only_left, raw_calibration]


@pytest.mark.parametrize("make", _bad_inputs(), ids=lambda f: f.__name__)
def test_open_sequence_bad_input(seq_dir, make):
    kwargs, error, match = make(seq_dir)
    with pytest.raises(error, match=match) as info:
        open_sequence(**kwargs)
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)


def test_unreadable_and_mismatched_images(seq_dir):
    (seq_dir / "image_0" / "000002.png").write_bytes(b"not an image at all")
    seq = open_sequence(seq_dir)
    with pytest.raises(SequenceError, match=r"image_0/000002.png: expected an image OpenCV can read"):
        seq.check_files()
    # a valid PNG signature with garbage after it passes the header check, fails on loading
    (seq_dir / "image_0" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)
    seq = open_sequence(seq_dir)
    seq.check_files()
    seq[1]
    with pytest.raises(SequenceError, match=r"000002.png: expected an image OpenCV can read, got an unreadable or corrupt"):
        list(seq)
    cv2.imwrite(str(seq_dir / "image_0" / "000002.png"), np.zeros((120, 150), np.uint8))
    with pytest.raises(SequenceError, match=r"image_1/000002.png: expected 150 x 120 pixels like 000002.png, got 160 x 120"):
        open_sequence(seq_dir)[2]
    cv2.imwrite(str(seq_dir / "image_1" / "000002.png"), np.zeros((120, 150), np.uint8))
    with pytest.raises(SequenceError, match=r"000002.png: expected 160 x 120 pixels like the first frame, got 150 x 120"):
        list(open_sequence(seq_dir))


def test_ground_truth_and_times_of_another_length(seq_dir):
    lines = (seq_dir / "poses.txt").read_text().splitlines()
    (seq_dir / "poses.txt").write_text("\n".join(lines[:3]) + "\n")
    seq = open_sequence(seq_dir)
    with pytest.raises(TrajectoryError, match=r"poses.txt: expected 4 poses in the ground truth, one per frame of the sequence, got 3"):
        seq.ground_truth()
    (seq_dir / "times.txt").write_text("0\n0.1\n")
    with pytest.raises(SequenceError, match=r"times.txt: expected 4 timestamps, one per frame, got 2"):
        seq.timestamps()


def test_plot_trajectory(tmp_path):
    pytest.importorskip("matplotlib")
    from gtsam_rotfit.odometry.plot import plot_trajectory

    rng = np.random.default_rng(8)
    Q = random_trajectory(rng, 10)
    P, _ = compose_error(rng, Q, np.full(9, 0.5), np.full(9, 0.05))
    p = plot_trajectory(tmp_path / "t.png", {"estimate": P, "other": Q}, Q, title="test")
    img = cv2.imread(str(p))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 200


def test_top_view_of_a_straight_path_is_a_strip_and_aligned_as_the_ate():
    """A straight 60 m path: the view spans the path plus a margin, not +-30 m
    sideways; the estimates are drawn SE(3)-aligned to the ground truth, as
    the ATE is computed (the same number)."""
    from gtsam_rotfit.core.rotation import expmap
    from gtsam_rotfit.odometry.plot import MARGIN, MIN_ASPECT, top_view, view_limits

    F = 61
    G = np.tile(np.eye(4), (F, 1, 1))
    G[:, 2, 3] = np.linspace(0.0, 60.0, F)
    G[:, 0, 3] = 0.02 * np.sin(np.arange(F) / 5.0)
    R = expmap(np.array([0.0, 0.05, 0.0]))  # the estimate's heading off by 3 degrees, and shifted
    P = G.copy()
    P[:, :3, :3] = R
    P[:, :3, 3] = G[:, :3, 3] @ R.T + np.array([1.0, 0.0, 2.0])
    curves, Q = top_view({"estimate": P}, G)
    xz, ate = curves["estimate"]
    np.testing.assert_allclose(xz, Q, atol=1e-9)  # a rigid copy aligns onto the ground truth
    assert ate == pytest.approx(absolute_trajectory_error(P, G, align=True).rms, abs=1e-12) and ate < 1e-9
    (x0, x1), (z0, z1) = view_limits(np.concatenate([xz, Q]))
    long_side = 60.04
    assert z0 == pytest.approx(-MARGIN * long_side, abs=0.01) and z1 == pytest.approx(60 + MARGIN * long_side, abs=0.01)
    assert x1 - x0 == pytest.approx((MIN_ASPECT + 2 * MARGIN) * long_side, rel=1e-3)  # about +-6 m, not +-30
    raw, _ = top_view({"estimate": P}, G, align=False)
    np.testing.assert_array_equal(raw["estimate"][0], P[:, [0, 2], 3])
    assert raw["estimate"][1] is None
