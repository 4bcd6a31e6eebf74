//! Training as a tick-driven state machine (paper section 3).
