//! MAVLink message mapping between generated MAVLink types and planar telemetry / thrust.
