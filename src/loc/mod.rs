//! Localization: the NCC pose search over rendered candidates, PnP refinement against the
//! render, and the relocalizer that joins them.

pub mod ncc;
#[cfg(feature = "opencv")]
pub mod refine;
#[cfg(feature = "opencv")]
pub mod relocalize;
