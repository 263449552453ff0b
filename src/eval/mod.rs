//! Evaluation: photometric and depth quality of rendered maps; trajectory error (APE/RPE as
//! evo computes it).

pub mod photometric;
pub mod plot;
pub mod trajectory;
