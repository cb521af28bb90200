"""TacGraph's factors (paper section IV-C): residuals, their compiled twins, the GTSAM glue."""
