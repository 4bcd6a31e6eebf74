//! A small deterministic PRNG for training sets and initial weights.
