//! Many environments stepped together over threads, with auto-reset.
