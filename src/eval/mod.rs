//! Evaluation: photometric and depth quality of rendered maps (later: APE/RPE, the paper's
//! tables, plots).

pub mod photometric;
