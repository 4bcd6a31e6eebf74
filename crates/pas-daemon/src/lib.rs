//! # pas-daemon — the stand-alone control unit
//!
//! The hard-periodic control thread, the NDJSON/TCP protocol, the control lease and the MCAP
//! recorder.
//!
//! # Layout
//! (filled in as the modules land)
