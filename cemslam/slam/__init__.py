"""The SLAM pipeline: stream frames, track, optimize, write."""
