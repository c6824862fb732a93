"""Pose estimators: the EKF modes, EKF-SLAM on wall landmarks, NorthStar heading handling."""
