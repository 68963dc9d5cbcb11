"""The HMD-side client: capture, calibration and undistortion, trackers, streaming."""
