//! The sans-IO companion state machine: MAVLink messages and time in, setpoints and commands out.
