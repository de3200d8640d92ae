//! Small dense neural networks with hand-written, finite-difference-checked gradients.
