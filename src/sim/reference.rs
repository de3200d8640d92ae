//! Reader and verifier for the recorded drone2d reference files.
