//! Training the map: the photometric, reprojection and range-sensor depth losses and their
//! gradients, per-image exposure, Adam on the GPU, and densification.

pub mod adam;
pub mod densify;
pub mod depth;
pub mod exposure;
pub mod loss;
pub mod reproj;
