"""activescrew.calibration."""
