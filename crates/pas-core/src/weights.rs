//! The weights file: versioned, self-describing, checksummed.
