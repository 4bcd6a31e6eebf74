//! The simulated stage: driver, Preisach hysteresis, creep, mechanics, encoder.
