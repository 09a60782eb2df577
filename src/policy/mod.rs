//! The ONNX policy file: the actor as data, export, load through tract, metadata checks.

pub mod network;
