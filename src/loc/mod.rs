//! Localization: the NCC pose-search reduction (later: the search, PnP refinement, the tracker).

pub mod ncc;
