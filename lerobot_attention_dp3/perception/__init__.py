"""What the preprocessor sees with: camera calibration, point-cloud and field geometry, target segmenters."""
