//! Device backend: PWM through Linux PWM sysfs, encoder counts through the counter subsystem.
