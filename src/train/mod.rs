//! Training the map: the photometric, reprojection and range-sensor depth losses and their
//! gradients, Adam on the GPU, and densification.

pub mod adam;
pub mod densify;
pub mod depth;
pub mod loss;
pub mod reproj;
