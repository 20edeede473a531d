//! Calibration maths: pivot, paired-point registration, hand-eye, temporal.
