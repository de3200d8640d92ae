//! Tokio drivers at the I/O edge: UDP, TCP and serial links, timers and shutdown.
