//! gsreloc: visual relocalization and tracking on 3D Gaussian Splatting maps, on Vulkan compute.

pub mod assets;
pub mod daemon;
pub mod data;
pub mod eval;
pub mod features;
pub mod geom;
pub mod gpu;
pub mod loc;
pub mod map;
pub mod progress;
pub mod scratch;
pub mod splat;
pub mod train;

#[cfg(feature = "onnx")]
pub use features::onnx;
