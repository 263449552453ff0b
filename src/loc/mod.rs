//! Localization: the NCC pose search over rendered candidates, PnP refinement against the
//! render, and the relocalizer that joins them.

pub mod align;
pub mod keyframe;
pub mod ncc;
#[cfg(feature = "opencv")]
pub mod refine;
#[cfg(feature = "opencv")]
pub mod relocalize;
pub mod search;

/// How much refinement a frame can afford: render size (1/`downsample`) and iterations.
/// (Outside the OpenCV-gated modules: the daemon's budget speaks of it in any build.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RefineLevel {
    pub downsample: u32,
    pub iterations: u32,
}
