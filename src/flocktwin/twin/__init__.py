"""Layer 3, the twin core: grey-box model, estimator, calibration. Never imports the testbed."""
