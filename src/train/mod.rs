//! Training the map: the photometric and reprojection losses and their gradients, Adam on
//! the GPU, and densification.

pub mod adam;
pub mod densify;
pub mod loss;
pub mod reproj;
