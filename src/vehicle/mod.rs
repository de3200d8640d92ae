//! The SITL vehicle state machine: modes, arming, AUTO controller, lockstep and episodes.
