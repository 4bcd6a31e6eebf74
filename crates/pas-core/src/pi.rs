//! PI feedback with anti-windup and bumpless switching.
