//! Output limiter: duty in [0, 1], optional slew limit, non-finite values held off.
