"""End to end on a rendered sequence: the pipeline's accuracy against the
Cramer-Rao bound of the setup, and ``gtsam-rotfit odometry`` (outputs, metrics,
exit statuses, bad input in one line)."""

from __future__ import annotations

import json
import re
import shutil
import warnings
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from gtsam_rotfit.cli import main
from gtsam_rotfit.core.exceptions import ConvergenceWarning
from gtsam_rotfit.odometry import synthetic as syn
from gtsam_rotfit.odometry.metrics import absolute_trajectory_error, relative_pose_error
from gtsam_rotfit.odometry.pipeline import OdometryConfig, run_odometry
from gtsam_rotfit.odometry.sequence import open_sequence
from gtsam_rotfit.odometry.trajectory import read_kitti_poses, read_tum

from helpers import kitti_sequence

N_FRAMES = 10
SIZE = (320, 240)
NOISE = 1.0        # grey levels of image noise


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """10 frames, 320 x 240 px, KITTI-like rig (f = 298 px, b = 0.54 m), street scene at
    5-30 m, 0.8 m forward per frame with yaw swings; written in the KITTI layout."""
    rng = np.random.default_rng(11)
    scene = syn.street_scene(rng)
    rig = syn.kitti_like_rig(SIZE)
    poses = syn.forward_trajectory(N_FRAMES, rng=rng)
    seq = syn.render_sequence(scene, rig, poses, noise_sigma=NOISE, rng=rng)
    root = syn.write_kitti_sequence(tmp_path_factory.mktemp("synthetic") / "seq", seq)
    return seq, root


@pytest.fixture(scope="module")
def result(rendered):
    seq, root = rendered
    s = open_sequence(root)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)   # nothing may be lost here
        return run_odometry(s, s.rig, OdometryConfig(keep_correspondences=True))


# ------------------------------------------------------- the expected error
def _skew(Y):
    S = np.zeros(Y.shape + (3,))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -Y[:, 2], Y[:, 1], -Y[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = Y[:, 2], -Y[:, 1], Y[:, 0]
    return S


def motion_crlb(points, K, b, T, sigma):
    """Cramer-Rao bound (6x6, right tangent (omega, v)) of the motion T (pose of frame
    k+1 in frame k) from the 8 pixel coordinates (left and right, both frames) of each
    point, iid noise sigma px; the points (frame-k coordinates) are unknowns, eliminated
    by the Schur complement. Independent of the package: pinhole projection only."""
    f, fy = K[0, 0], K[1, 1]
    R, t = T[:3, :3], T[:3, 3]
    X = np.asarray(points, float)
    Y = (X - t) @ R                                    # frame k+1 coordinates R^T (X - t)

    def dproj(P, off):                                 # d(pixel)/d(camera point), camera at x = off
        x, y, z = P[:, 0] - off, P[:, 1], P[:, 2]
        J = np.zeros((len(P), 2, 3))
        J[:, 0, 0], J[:, 0, 2] = f / z, -f * x / z**2
        J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * y / z**2
        return J

    n = len(X)
    Jx, Jp = np.zeros((n, 8, 3)), np.zeros((n, 8, 6))
    Jx[:, 0:2], Jx[:, 2:4] = dproj(X, 0.0), dproj(X, b)
    for rows, off in ((slice(4, 6), 0.0), (slice(6, 8), b)):
        A = dproj(Y, off)
        Jx[:, rows] = A @ R.T                          # dY/dX = R^T
        Jp[:, rows, :3] = A @ _skew(Y)                 # T Exp(omega, v): dY/domega = [Y]x
        Jp[:, rows, 3:] = -A                           # dY/dv = -I
    JpJx = np.einsum("nki,nkj->nij", Jp, Jx)
    info = np.einsum("nki,nkj->ij", Jp, Jp) - np.einsum(
        "nij,njk,nlk->il", JpJx, np.linalg.inv(np.einsum("nki,nkj->nij", Jx, Jx)), JpJx)
    return np.linalg.inv(info) * sigma**2


def _bilinear(img, x):
    x0 = np.floor(x).astype(int)
    a = x - x0
    i, j = x0[:, 1], x0[:, 0]
    return ((1 - a[:, 0]) * (1 - a[:, 1]) * img[i, j] + a[:, 0] * (1 - a[:, 1]) * img[i, j + 1]
            + (1 - a[:, 0]) * a[:, 1] * img[i + 1, j] + a[:, 0] * a[:, 1] * img[i + 1, j + 1])


def disparity_errors(seq, res):
    """Disparity errors (px) of the pipeline's inlier points against the rendered depth at
    their left pixels (away from depth edges)."""
    K, b = seq.rig.camera1.K, seq.rig.baseline
    out = []
    for c in res.correspondences:
        x, Z = c.x_left[c.inliers], c.r[c.inliers][:, 2]
        D = seq.depth[c.index].astype(float)
        h, w = D.shape
        xi = np.clip(np.floor(x).astype(int), 1, [w - 3, h - 3])
        nb = np.stack([D[xi[:, 1] + dy, xi[:, 0] + dx] for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2)])
        smooth = (nb.max(0) - nb.min(0)) < 0.02 * nb.min(0)     # one plane around the point
        Zt = _bilinear(D, np.clip(x, 1, [w - 3, h - 3]))
        out.append((K[0, 0] * b * (1 / Z - 1 / Zt))[smooth])
    return np.concatenate(out)


def test_pipeline_within_the_bound_of_the_setup(rendered, result):
    """RPE and ATE against the Cramer-Rao bound of this setup (pixel noise, baseline,
    focal length, the points' depths 5-30 m and count), at the measured feature accuracy."""
    seq, _ = rendered
    res = result
    assert len(res.poses) == N_FRAMES and not any(f.lost for f in res.frames)
    assert all(f.converged for f in res.frames)
    assert min(f.inliers for f in res.frames[1:]) >= 50
    # feature accuracy: the stereo disparity error against the rendered depth. Image noise
    # 1 grey level on gradients of ~15 levels/px over a 21 x 21 KLT window gives a few
    # hundredths of a pixel; sub-pixel tracking must hold it below 0.2 px
    dd = disparity_errors(seq, res)
    sigma_loc = float(np.sqrt(np.mean(dd**2)) / np.sqrt(2))     # per coordinate: d = x_l - x_r
    assert dd.size > 500 and sigma_loc < 0.2
    K, b = seq.rig.camera1.K, seq.rig.baseline
    C = [motion_crlb(c.r_ref[c.inliers], K, b, np.linalg.inv(seq.poses[c.ref_index]) @ seq.poses[c.index],
                     sigma_loc) for c in res.correspondences]
    # expected RMS per frame of |rotation error| and |translation error|: sqrt(trace) of the blocks
    rot_bound = np.degrees(np.sqrt(np.mean([np.trace(c[:3, :3]) for c in C])))
    trans_bound = np.sqrt(np.mean([np.trace(c[3:, 3:]) for c in C]))
    # ATE: the worst case of these per-frame errors is a systematic one (the same error at
    # every frame, a drift), which grows linearly, not as a random walk: chain the true
    # motions with a constant error of the bound's size (rotation about the vertical axis,
    # translation along the optical axis) and align as the ATE does
    drift = np.eye(4)
    drift[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(4 * rot_bound), 0.0]))[0]
    drift[2, 3] = 4 * trans_bound
    P = seq.poses.copy()
    for k in range(1, N_FRAMES):
        P[k] = P[k - 1] @ (np.linalg.inv(seq.poses[k - 1]) @ seq.poses[k]) @ drift
    ate_bound = absolute_trajectory_error(P, seq.poses).rms
    # measured (seed 11, engine 2c4812b; pytest -s prints them): sigma_loc 0.042 px, bound
    # 0.0036 deg and 1.27 mm per frame; frame-to-frame RPE 0.0089 deg and 3.56 mm (windowed
    # 0.0098 deg, 3.79 mm): 2.4x and 2.8x the bound, since the temporal KLT matches (16 %
    # scale change at 5 m) are less accurate than the stereo ones the bound is computed
    # from. Factor 4: that and the spread of an RMS over 9 frames (chi-square, 27 dof:
    # +/- 30 % at 2 sigma). ATE 7.7 mm (its bound 14.6 mm): the translation errors are
    # mostly a systematic +2.5 to +4 mm/frame along z (0.3 % scale)
    print(f"\nsigma_loc {sigma_loc:.4f} px; bound per frame {rot_bound:.5f} deg, {trans_bound * 1e3:.2f} mm; "
          f"ATE bound {ate_bound * 1e3:.1f} mm; estimated sigma {res.sigma:.4f} px")
    for name, P in (("frame-to-frame", res.frame_to_frame), ("windowed", res.poses)):
        rpe = relative_pose_error(P, seq.poses)
        ate = absolute_trajectory_error(P, seq.poses)
        print(f"{name}: RPE {rpe.rotation_rms_deg:.5f} deg, {rpe.translation_rms * 1e3:.2f} mm per frame; "
              f"ATE {ate.rms * 1e3:.2f} mm")           # pytest -s shows the measured numbers
        assert rpe.rotation_rms_deg < 4 * rot_bound, (name, rpe.rotation_rms_deg, rot_bound)
        assert rpe.translation_rms < 4 * trans_bound, (name, rpe.translation_rms, trans_bound)
        assert ate.rms < ate_bound, (name, ate.rms, ate_bound)
    # the estimated sigma is the stereo residuals' (rectified rows: y only); same order
    assert 0.2 * sigma_loc < res.sigma < 3 * sigma_loc


# ---------------------------------------------------------------- the CLI
def test_odometry_help_is_light():
    """`gtsam-rotfit odometry --help` imports neither OpenCV, GTSAM, scipy nor matplotlib."""
    import subprocess
    import sys

    code = ("import sys\nfrom gtsam_rotfit.cli import main\n"
            "try:\n    main(['odometry', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('gtsam', 'matplotlib', 'scipy', 'cv2') if m in sys.modules), file=sys.stderr)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "HEAVY []" in res.stderr, res.stderr
    assert "--left DIR" in res.stdout and "exit status: 0 ok, 1 frames lost" in res.stdout


def run(argv, capsys):
    status = main(argv)
    out, err = capsys.readouterr()
    return status, out, err


def test_cli_end_to_end(rendered, tmp_path, capsys):
    seq, root = rendered
    out = tmp_path / "out"
    status, text, err = run(["odometry", str(root), "-o", str(out), "--no-progress"], capsys)
    assert status == 0, err
    assert err == ""
    for name in ("trajectory_kitti.txt", "trajectory_tum.txt", "frame_to_frame_kitti.txt",
                 "frame_to_frame_tum.txt", "frames.csv", "metrics.json", "trajectory.png"):
        assert (out / name).is_file(), name
    P = read_kitti_poses(out / "trajectory_kitti.txt")
    assert P.shape == (N_FRAMES, 4, 4)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    stamps, Pt = read_tum(out / "trajectory_tum.txt")
    np.testing.assert_allclose(stamps, 0.1 * np.arange(N_FRAMES), atol=1e-9)   # times.txt
    np.testing.assert_allclose(Pt, P, atol=1e-10)
    # the printed and saved metrics are those of the written files against poses.txt
    m = json.loads((out / "metrics.json").read_text())
    rpe = relative_pose_error(P, seq.poses)
    ate = absolute_trajectory_error(P, seq.poses)
    e = m["metrics"]["estimate"]
    assert e["rpe_rotation_deg_per_frame"] == pytest.approx(rpe.rotation_rms_deg, rel=1e-6)
    assert e["rpe_translation_m_per_frame"] == pytest.approx(rpe.translation_rms, rel=1e-6)
    assert e["ate_m"] == pytest.approx(ate.rms, rel=1e-6)
    assert m["frames"]["lost"] == [] and m["frames"]["not_converged"] == []
    assert f"{e['ate_m']:.4g}" in text and "RPE rot (deg/frame)" in text
    # same geometry bound as the pipeline test, loosely: 0.8 m steps measured to millimetres
    assert rpe.translation_rms < 0.02 and rpe.rotation_rms_deg < 0.05
    rows = (out / "frames.csv").read_text().splitlines()
    assert len(rows) == N_FRAMES + 1 and rows[0].startswith("frame,converged,lost,inliers")
    assert cv2.imread(str(out / "trajectory.png")) is not None


def test_cli_explicit_folders_and_options(rendered, tmp_path, capsys):
    _, root = rendered
    gt = tmp_path / "gt.txt"
    shutil.copy(root / "poses.txt", gt)
    out = tmp_path / "out"
    status, text, err = run(["odometry", "--left", str(root / "image_0"), "--right", str(root / "image_1"),
                             "--calib", str(root / "calib.txt"), "--gt", str(gt), "-n", "3", "--window", "0",
                             "-o", str(out), "--no-plot", "--no-progress"], capsys)
    assert status == 0, err
    assert "3 of 10 frames" in text and not (out / "trajectory.png").exists()
    P = read_kitti_poses(out / "trajectory_kitti.txt")
    # --window 0: the back-end is off, the estimate is the frame-to-frame chain
    np.testing.assert_allclose(P, read_kitti_poses(out / "frame_to_frame_kitti.txt"), atol=1e-12)


def test_cli_isam2_backend_prints_its_per_frame_times(rendered, tmp_path, capsys):
    seq, root = rendered
    out = tmp_path / "out"
    status, text, err = run(["odometry", str(root), "-o", str(out), "--backend", "isam2", "--no-plot",
                             "--no-progress"], capsys)
    assert status == 0, err
    assert re.search(r"back-end \(isam2\): per frame median [0-9.]+ ms", text), text
    P = read_kitti_poses(out / "trajectory_kitti.txt")
    rpe = relative_pose_error(P, seq.poses)
    assert rpe.translation_rms < 0.02 and rpe.rotation_rms_deg < 0.05  # as the window's, loosely


def test_cli_lost_frame_exit_1(rendered, tmp_path, capsys):
    """A blank frame cannot be tracked: reported lost, outputs written, exit status 1."""
    _, root = rendered
    seq_dir = tmp_path / "seq"
    shutil.copytree(root, seq_dir)
    for side in ("image_0", "image_1"):
        cv2.imwrite(str(seq_dir / side / "000002.png"), np.full((SIZE[1], SIZE[0]), 128, np.uint8))
    out = tmp_path / "out"
    status, text, err = run(["odometry", str(seq_dir), "-n", "4", "-o", str(out), "--no-progress", "--no-plot"],
                            capsys)
    assert status == 1
    assert err.strip().count("\n") == 0
    assert "1 of 4 frames lost (frames 2)" in err
    assert "lost 1 (frames 2)" in text
    assert (out / "trajectory_kitti.txt").is_file()
    rows = [r.split(",") for r in (out / "frames.csv").read_text().splitlines()[1:]]
    assert [r[2] for r in rows] == ["0", "0", "1", "0"]


def test_cli_not_converged_counts(rendered, tmp_path, capsys, monkeypatch):
    """Frames whose fit did not converge are counted apart from lost ones (the engine stubbed)."""
    _, root = rendered
    import gtsam_rotfit.odometry.pipeline as pipeline

    def fake(frames, rig, config=None, *, progress=None):
        n = len(frames)
        for i, _ in enumerate(frames):
            if progress:
                progress(i + 1, n)
        F = [SimpleNamespace(index=i, converged=i not in (1, 3), lost=i == 3, inliers=40, matches=50,
                             sigma=0.3, message="stub") for i in range(n)]
        P = np.tile(np.eye(4), (n, 1, 1))
        P[:, 2, 3] = 0.8 * np.arange(n)
        return SimpleNamespace(poses=P, frame_to_frame=P, frames=tuple(F), sigma=0.3)

    monkeypatch.setattr(pipeline, "run_odometry", fake)
    status, text, err = run(["odometry", str(root), "-n", "5", "-o", str(tmp_path / "o"), "--no-plot",
                             "--progress"], capsys)
    assert status == 1
    assert "1 of 5 frames lost (frames 3), 1 not converged (frames 1)" in err
    assert "odometry [" in err and "5/5" in err      # the progress bar


def test_cli_first_order_switch(rendered, tmp_path, capsys, monkeypatch):
    """--first-order passes OdometryConfig(second_order=False); without it the engine's
    default (second order) is used (the engine stubbed)."""
    _, root = rendered
    import gtsam_rotfit.odometry.pipeline as pipeline

    seen = []

    def fake(frames, rig, config=None, *, progress=None):
        seen.append(config)
        n = len(frames)
        F = [SimpleNamespace(index=i, converged=True, lost=False, inliers=40, matches=50, sigma=0.3,
                             message="stub") for i in range(n)]
        P = np.tile(np.eye(4), (n, 1, 1))
        P[:, 2, 3] = 0.8 * np.arange(n)
        return SimpleNamespace(poses=P, frame_to_frame=P, frames=tuple(F), sigma=0.3)

    monkeypatch.setattr(pipeline, "run_odometry", fake)
    for extra in (["--first-order"], [], ["--first-order", "--window", "0"]):
        status, _, _ = run(["odometry", str(root), "-n", "3", "-o", str(tmp_path / "o"), "--no-plot",
                            "--no-progress", *extra], capsys)
        assert status == 0
    assert seen[0] == OdometryConfig(second_order=False)
    assert seen[1] is None and OdometryConfig().second_order is True
    assert seen[2] == OdometryConfig(second_order=False, window=0)


def _bad_cases():
    def missing_folder(root, tmp):
        return [str(tmp / "nope")], r"nope: expected a sequence folder .*got no such folder"

    def unequal_counts(root, tmp):
        (root / "image_1" / "000009.png").unlink()
        return [str(root)], r"expected as many right images as left images, got 10 in .*image_0 and 9 in .*image_1"

    def unreadable_image(root, tmp):
        (root / "image_0" / "000004.png").write_text("this is not a PNG")
        return [str(root)], r"image_0/000004.png: expected an image OpenCV can read"

    def corrupt_image(root, tmp):   # passes the header check, found when frame 1 is loaded
        (root / "image_1" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
        return [str(root)], r"image_1/000001.png: expected an image OpenCV can read, got an unreadable or corrupt"

    def calib_missing_key(root, tmp):
        lines = (root / "calib.txt").read_text().splitlines()
        (root / "calib.txt").write_text("\n".join(s for s in lines if not s.startswith("P0:")) + "\n")
        return [str(root)], r"calib.txt: expected the projection matrices 'P0:' and 'P1:' .*missing 'P0'; found labels P1, P2, P3, Tr"

    def gt_other_length(root, tmp):
        lines = (root / "poses.txt").read_text().splitlines()
        (tmp / "gt.txt").write_text("\n".join(lines[:7]) + "\n")
        return [str(root), "--gt", str(tmp / "gt.txt")], r"gt.txt: expected 10 poses in the ground truth, one per frame of the sequence, got 7"

    def gt_in_folder_other_length(root, tmp):
        lines = (root / "poses.txt").read_text().splitlines()
        (root / "poses.txt").write_text("\n".join(lines + lines[:1]) + "\n")
        return [str(root)], r"poses.txt: expected 10 poses .* got 11"

    def no_sequence(root, tmp):
        return ["--left", str(root / "image_0")], r"expected a sequence folder, or the left and right image folders and the calibration file, got only left"

    def output_is_file(root, tmp):
        (tmp / "out.txt").write_text("")
        return [str(root), "-o", str(tmp / "out.txt")], r"expected an output folder, got the file"

    return [missing_folder, unequal_counts, unreadable_image, corrupt_image, calib_missing_key, gt_other_length,
            gt_in_folder_other_length, no_sequence, output_is_file]


@pytest.mark.parametrize("make", _bad_cases(), ids=lambda f: f.__name__)
def test_cli_bad_input_one_line_exit_2(rendered, tmp_path, capsys, make):
    _, root = rendered
    seq_dir = tmp_path / "seq"
    shutil.copytree(root, seq_dir)
    argv, match = make(seq_dir, tmp_path)
    status, text, err = run(["odometry", *argv, "-o", str(tmp_path / "out"), "--no-progress", "--no-plot"]
                            if "-o" not in argv else ["odometry", *argv, "--no-progress", "--no-plot"], capsys)
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("gtsam-rotfit odometry: error: ")
    import re

    assert re.search(match, lines[0]), lines[0]


# ------------------------------------------------------- real KITTI (slow)
# The KITTI snippets (CC BY-NC-SA, never committed): folders KITTI_sequence_1, _2 with
# image_l/ image_r/ calib.txt poses.txt, under $GTSAM_ROTFIT_KITTI_DIR (helpers.kitti_sequence).
@pytest.mark.slow
@pytest.mark.parametrize("name", ["KITTI_sequence_1", "KITTI_sequence_2"])
def test_cli_real_kitti(name, tmp_path, capsys):
    root = kitti_sequence(name)
    out = tmp_path / "out"
    status, text, err = run(["odometry", str(root), "-o", str(out), "--no-progress"], capsys)
    m = json.loads((out / "metrics.json").read_text())
    bad = len(m["frames"]["lost"]) + len(m["frames"]["not_converged"])
    assert status == (1 if bad else 0), err
    assert bad <= 5, m["frames"]                       # a handful reported, not a lost sequence
    e = m["metrics"]["estimate"]
    # sanity of the plumbing on real data (the must-hold comparisons against the baselines are
    # benchmarks/bench_odometry.py's): 51 frames of ~1.1 m each. Measured with engine 2c4812b:
    # sequence 1 RPE 0.060 deg and 0.015 m per frame, ATE 0.18 m; sequence 2 0.045 deg,
    # 0.158 m per frame (its path 15 % too long), ATE 2.3 m
    assert e["rpe_rotation_deg_per_frame"] < 0.2 and e["rpe_translation_m_per_frame"] < 0.25
    assert e["ate_m"] < 5.0
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.tools import file_interface

    ref = file_interface.read_kitti_poses_file(str(root / "poses.txt"))
    est = file_interface.read_kitti_poses_file(str(out / "trajectory_kitti.txt"))
    for relation, key in ((evo_metrics.PoseRelation.translation_part, "rpe_translation_m_per_frame"),
                          (evo_metrics.PoseRelation.rotation_angle_deg, "rpe_rotation_deg_per_frame")):
        rpe = evo_metrics.RPE(relation, delta=1, delta_unit=evo_metrics.Unit.frames)
        rpe.process_data((ref, est))
        # the file holds 13 digits; evo's angle uses arccos (~1e-8 rad at small angles)
        assert rpe.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(e[key], rel=1e-5)
    est.align(ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(e["ate_m"], rel=1e-6)
