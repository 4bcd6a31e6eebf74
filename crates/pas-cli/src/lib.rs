//! # pas-cli — the host command line
//!
//! # Layout
//! (filled in as the modules land)
