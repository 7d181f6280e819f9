"""The GTSAM side: factors on Rot3/Pose3, the fits and the robust options."""
