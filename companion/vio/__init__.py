"""Visual-inertial odometry: feature tracking, IMU preintegration, estimator, landmarks."""
