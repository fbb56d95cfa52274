"""Diagnostics that run pieces of the pipeline on chosen frames (above `cemslam.slam`, below the CLI)."""
