//! Model-based controllers that know the true dynamics of a task: the SITL
//! vehicle's AUTO mode and a second expert for demonstrations.
