"""Stereo visual odometry on the package's noise model (issue 11).

The engine is :func:`gtsam_rotfit.odometry.pipeline.run_odometry` (front-end
in :mod:`.frontend`, frame-to-frame motion in :mod:`.motion`, sliding-window
back-end in :mod:`.backend`).
"""
