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
#[cfg(feature = "opencv")]
pub mod track;

/// How much the relocalizer's refinement does: render size (1/`downsample`) and iterations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RefineLevel {
    pub downsample: u32,
    pub iterations: u32,
}
