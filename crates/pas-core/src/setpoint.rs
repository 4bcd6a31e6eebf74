//! Setpoint generators: shaped point-to-point moves, circle and sine trajectories.
