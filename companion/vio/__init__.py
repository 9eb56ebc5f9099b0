"""Visual-inertial odometry: feature tracking, IMU preintegration, estimator, landmarks.

- :mod:`companion.vio.imu_buffer`: IMU stream buffer and monitor (gaps, duplicates, reordering,
  reboots, NaN, rate; ok / too slow / too gappy / stale verdicts).
- :mod:`companion.vio.preintegration`: on-manifold preintegration with bias Jacobians and covariance.
- :mod:`companion.vio.frontend`: Shi-Tomasi + pyramidal KLT tracker with forward-backward and
  essential-matrix checks, IMU-predicted rotation, keyframe flag.
- :mod:`companion.vio.initialization`: VINS-style visual-inertial initialisation.
- :mod:`companion.vio.estimator`: sliding-window visual-inertial estimator (outputs Pose,
  SparsePoints, VioHealth).
- :mod:`companion.vio.ekf_triangulation`: metric points triangulated from the autopilot's EKF poses.
- :mod:`companion.vio.source`: the configured source (``vio`` or ``ekf``) behind one entry point.
"""
