//! gsreloc-synth: a deterministic procedural town written as a KITTI-360 dataset.
//!
//! `town` lays out the streets and objects, `scene` holds them for ray casting, `drive` makes
//! the rig and the drives, `render` is the camera and LiDAR ray caster, `dataset` writes it all.

pub mod dataset;
pub mod drive;
pub mod render;
pub mod scene;
pub mod town;
