//! Turning-value tracker: the last upper and lower reversal points of an axis.
