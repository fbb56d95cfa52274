"""cemslam: RGB-D visual odometry and SLAM with a continuous motion-field front end and a GTSAM back end."""

__version__ = "0.1.0"
