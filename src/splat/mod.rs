//! Gaussian splatting: the record, the CPU reference renderer (forward and backward), PLY
//! exchange, and the GPU renderer.

pub mod blocks;
pub mod cpu;
pub mod gaussian;
pub mod gpu;
pub mod lod;
pub mod ply;

pub use gaussian::{random_scene, Gaussian};
