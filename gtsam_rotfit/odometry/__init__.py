"""Stereo visual odometry on rectified image sequences.

Input and evaluation (numpy and OpenCV; no GTSAM):

- :mod:`.sequence`: a stereo image sequence on disk (KITTI odometry layout
  ``image_0/ image_1/ calib.txt``, the ``image_l/ image_r/`` variant, or
  explicit folders and calibration file), loaded lazily in grayscale:
  :func:`open_sequence`, :class:`StereoSequence`, :class:`SequenceError`.
- :mod:`.trajectory`: KITTI and TUM trajectory files:
  :func:`read_kitti_poses`, :func:`write_kitti_poses`, :func:`read_tum`,
  :func:`write_tum`, :class:`TrajectoryError`.
- :mod:`.metrics`: relative pose error per frame and absolute trajectory
  error after SE(3) alignment, as ``evo_rpe`` / ``evo_ape --align``:
  :func:`relative_pose_error`, :func:`absolute_trajectory_error`,
  :func:`umeyama_alignment`.
- :mod:`.tracks`: landmark tracks of a rectified stereo rig
  (:class:`StereoTracks`): GTSAM's stereo VO files (:func:`read_gtsam_vo`,
  KITTI-00 ships in the gtsam wheel), a KITTI-like synthetic sequence with
  ground truth (:func:`kitti_like_tracks`) and GTSAM's stereo bundle
  adjustment of them (:func:`stereo_ba_graph`).
- :mod:`.plot`: :func:`plot_trajectory` (top view, matplotlib).
- :mod:`.synthetic`: rendered stereo sequences of a textured scene with known
  poses, written in the KITTI layout: :func:`render_sequence`,
  :func:`write_kitti_sequence`, :func:`street_scene`.

The engine: :func:`run_odometry` (:mod:`.pipeline`; front-end in
:mod:`.frontend`, frame-to-frame motion in :mod:`.motion`, sliding-window
back-end in :mod:`.backend`) turns the frames and the rig into an
:class:`OdometryResult`.

Names are imported on first use (PEP 562), so that importing this package
does not load OpenCV, GTSAM or matplotlib.
"""

from __future__ import annotations

_LAZY = {
    # sequence.py
    "StereoSequence": ".sequence",
    "SequenceError": ".sequence",
    "open_sequence": ".sequence",
    # trajectory.py
    "TrajectoryError": ".trajectory",
    "read_kitti_poses": ".trajectory",
    "write_kitti_poses": ".trajectory",
    "read_tum": ".trajectory",
    "write_tum": ".trajectory",
    "read_trajectory": ".trajectory",
    # metrics.py
    "RelativePoseError": ".metrics",
    "AbsoluteTrajectoryError": ".metrics",
    "relative_pose_error": ".metrics",
    "absolute_trajectory_error": ".metrics",
    "umeyama_alignment": ".metrics",
    # plot.py
    "plot_trajectory": ".plot",
    # synthetic.py
    "TexturedPlane": ".synthetic",
    "SyntheticScene": ".synthetic",
    "SyntheticSequence": ".synthetic",
    "street_scene": ".synthetic",
    "forward_trajectory": ".synthetic",
    "render_sequence": ".synthetic",
    "write_kitti_sequence": ".synthetic",
    # tracks.py
    "StereoTracks": ".tracks",
    "read_gtsam_vo": ".tracks",
    "kitti_like_tracks": ".tracks",
    "stereo_ba_graph": ".tracks",
    # pipeline.py (the engine)
    "run_odometry": ".pipeline",
    "OdometryConfig": ".pipeline",
    "OdometryResult": ".pipeline",
    "FrameReport": ".pipeline",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = sorted(_LAZY)
