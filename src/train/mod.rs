//! Training the map: the photometric loss and its gradient, and Adam on the GPU.

pub mod adam;
pub mod loss;
