//! Controllers: one small trait over the shared state type, implemented by the learned policy and the classical hover/land controller.
