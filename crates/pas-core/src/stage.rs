//! The two-axis stage controller that the daemon's control thread and the experiments run.
