"""Trajectory error metrics (numpy only), as the ``evo`` package computes them.

Relative pose error, per frame (``evo_rpe --delta 1 --delta_unit f``)
    For consecutive frames i, j = i + delta, the error of the estimated motion
    against the reference motion

        E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)

    with P the estimated and Q the reference camera-to-world poses. Reported:
    the rotation angle of E_i in degrees (``--pose_relation angle_deg``) and
    the norm of its translation (``--pose_relation trans_part``, metres), per
    frame pair, and their RMS. Invariant to the world frames of P and Q, so it
    needs no alignment.
Absolute trajectory error (``evo_ape --align``, translation part)
    The estimated positions p_i are aligned to the reference positions q_i by
    the SE(3) transform (R, t) minimizing sum |q_i - (R p_i + t)|^2 (Umeyama
    1991; with ``correct_scale`` the similarity s R p + t, ``evo_ape
    --align --correct_scale``); the ATE is the RMS of |q_i - (R p_i + t)|.

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between
two point patterns", IEEE TPAMI 13(4), 1991.
Z. Zhang, D. Scaramuzza, "A tutorial on quantitative trajectory evaluation
for visual(-inertial) odometry", IROS 2018.
M. Grupp, evo: Python package for the evaluation of odometry and SLAM, 2017.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.alignment import umeyama_alignment
from ..core.results import frozen_array as _frozen
from ..core.rotation import invert_rigid
from .trajectory import as_poses

__all__ = [
    "RelativePoseError",
    "AbsoluteTrajectoryError",
    "relative_pose_error",
    "absolute_trajectory_error",
    "umeyama_alignment",
    "rotation_angle_deg",
]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of rotation matrices (..., 3, 3), accurate at small angles.

    atan2(|axis part|, cos part) from the skew and the trace: arccos((tr R - 1)/2)
    alone loses half the digits near 0 (1e-8 rad would come out as ~1e-4 deg).
    """
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = 0.5 * np.linalg.norm(w, axis=-1)                   # sin(angle)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)      # cos(angle)
    return np.degrees(np.arctan2(s, c))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


@dataclass(frozen=True)
class RelativePoseError:
    """Relative pose error per frame pair (see the module docstring).

    Attributes
    ----------
    rotation_deg : ndarray, shape (F - delta,)
        Rotation angle of each E_i, degrees.
    translation : ndarray, shape (F - delta,)
        |translation of E_i|, in the poses' units (metres).
    delta : int
        Frames between the two poses of a pair.
    rotation_rms_deg, translation_rms : float
        RMS over the pairs (deg per ``delta`` frames, metres per ``delta`` frames).
    """

    rotation_deg: np.ndarray
    translation: np.ndarray
    delta: int

    def __post_init__(self):
        object.__setattr__(self, "rotation_deg", _frozen(self.rotation_deg))
        object.__setattr__(self, "translation", _frozen(self.translation))

    @property
    def rotation_rms_deg(self) -> float:
        return _rms(self.rotation_deg)

    @property
    def translation_rms(self) -> float:
        return _rms(self.translation)


@dataclass(frozen=True)
class AbsoluteTrajectoryError:
    """Position errors after the alignment (see the module docstring).

    Attributes
    ----------
    errors : ndarray, shape (F,)
        |q_i - (s R p_i + t)|, metres.
    rotation : ndarray, shape (3, 3)
    translation : ndarray, shape (3,)
    scale : float
        The alignment (1 without ``correct_scale``; identity without ``align``).
    aligned : ndarray, shape (F, 4, 4)
        The estimated poses after the alignment (rotation part s-free).
    rms : float
        The ATE: RMS of ``errors``.
    """

    errors: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    aligned: np.ndarray

    def __post_init__(self):
        for name in ("errors", "rotation", "translation", "aligned"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "scale", float(self.scale))

    @property
    def rms(self) -> float:
        return _rms(self.errors)


def _pair(estimate, reference):
    P = as_poses(estimate, "estimate")
    Q = as_poses(reference, "reference")
    if len(P) != len(Q):
        raise ValueError(
            f"Expected as many reference poses as estimated poses, got {len(Q)} reference and {len(P)} estimated"
        )
    return P, Q


def relative_pose_error(estimate, reference, delta: int = 1) -> RelativePoseError:
    """Relative pose error per ``delta`` frames (``evo_rpe`` with ``--delta_unit f``).

    Parameters
    ----------
    estimate, reference : array-like, shape (F, 4, 4)
        Camera-to-world poses, one per frame (any world frames).
    delta : int, default 1
        Frame step of the pairs (i, i + delta), i = 0 .. F - 1 - delta.

    Returns
    -------
    RelativePoseError
    """
    P, Q = _pair(estimate, reference)
    if int(delta) != delta or delta < 1:
        raise ValueError(f"Expected a positive integer `delta`, got {delta!r}")
    delta = int(delta)
    if len(P) <= delta:
        raise ValueError(f"Expected more than delta = {delta} poses, got {len(P)}")
    dP = invert_rigid(P[:-delta]) @ P[delta:]
    dQ = invert_rigid(Q[:-delta]) @ Q[delta:]
    E = invert_rigid(dQ) @ dP
    return RelativePoseError(rotation_angle_deg(E[:, :3, :3]), np.linalg.norm(E[:, :3, 3], axis=1), delta)


def absolute_trajectory_error(estimate, reference, *, align: bool = True,
                              correct_scale: bool = False) -> AbsoluteTrajectoryError:
    """Absolute trajectory error (translation part), as ``evo_ape --align``.

    Parameters
    ----------
    estimate, reference : array-like, shape (F, 4, 4)
        Camera-to-world poses, one per frame.
    align : bool, default True
        Align the estimated positions to the reference ones by SE(3) first
        (:func:`umeyama_alignment`); False compares the poses as given. For
        positions on one line (a straight drive) the rotation about the line
        is undetermined and does not change the errors: it is then the
        SVD's choice (so is ``aligned``'s rotation about that line).
    correct_scale : bool, default False
        Align by a similarity (monocular trajectories).

    Returns
    -------
    AbsoluteTrajectoryError
    """
    P, Q = _pair(estimate, reference)
    if align or correct_scale:
        # A straight trajectory leaves the rotation about its line undetermined;
        # the errors do not depend on it, so the SVD's choice is used there.
        R, t, s = umeyama_alignment(P[:, :3, 3], Q[:, :3, 3], with_scale=correct_scale, check_rank=False)
    else:
        R, t, s = np.eye(3), np.zeros(3), 1.0
    A = P.copy()
    A[:, :3, :3] = R @ P[:, :3, :3]
    A[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    err = np.linalg.norm(Q[:, :3, 3] - A[:, :3, 3], axis=1)
    return AbsoluteTrajectoryError(err, R, t, s, A)
