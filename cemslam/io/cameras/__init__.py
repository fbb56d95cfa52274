"""Calibration files of known cameras (data): one ``calibration.txt`` line each, read by `cemslam.io.camera_presets`."""
