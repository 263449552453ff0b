//! Evaluation: photometric and depth quality of rendered maps; trajectory error (APE/RPE as
//! evo computes it); relocalization in the field's metrics.

pub mod consistency;
pub mod photometric;
pub mod plot;
pub mod relocalization;
pub mod trajectory;
