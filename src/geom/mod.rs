//! Geometry in f64: SE(3) poses, the pinhole camera and the KITTI-360 frame conventions.

pub mod camera;
pub mod kitti360;
pub mod pose;

pub use camera::PinholeCamera;
pub use pose::{CameraToWorld, Se3, WorldToCamera};
