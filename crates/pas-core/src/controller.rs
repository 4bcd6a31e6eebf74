//! Per-axis controller composing LFFC, NN, PI and the limiter by mode.
