//! The NCC pose search's settings and the sideways shifts that stand for turns, outside the
//! OpenCV-gated relocalizer so that the search benchmark builds without OpenCV.

use crate::geom::PinholeCamera;
use crate::splat::lod::{coarsen, Detail};
use crate::splat::Gaussian;

#[derive(Debug, Clone)]
pub struct SearchConfig {
    /// Grid around the prior: ±`range_xy` metres in steps of `step_xy`, the full turn in
    /// steps of `step_yaw_deg` (the paper: 2 m, 10 degrees, ±15 m).
    pub range_xy: f64,
    pub step_xy: f64,
    pub step_yaw_deg: f64,
    /// Yaw offsets within ±`yaw_range_deg` (180: the full turn, the paper's search; a
    /// tracker recovering near its last pose searches less).
    pub yaw_range_deg: f64,
    /// Renders for NCC at 1/`downsample` of the image size.
    pub downsample: u32,
    /// Candidates rendered per batch.
    pub batch: u32,
    /// The paper's early stop: the first `early_fraction` of the candidates are visited in a
    /// random order; if the best of them scores at least `early_ncc` and its refinement
    /// succeeds, the search ends there. On locally normalised images unrelated views score
    /// under 0.1 and the truth 0.12-0.47 on the demo map (0.5 was set for the luma's scores).
    pub early_fraction: f64,
    pub early_ncc: f32,
    /// Coarse-to-fine: the grid at `coarse_factor` times the steps, then the fine grid only
    /// within half a coarse step of the `coarse_keep` best. 2 (4 m, 20 degrees): at 2.5 the
    /// revisit's frame 1152, in the turn, where the view changes fastest with position, had
    /// its nearest cells 2.2-2.8 m off and below 20 places; at 2 the best cell lay 1.4 m off.
    pub coarse_to_fine: bool,
    pub coarse_factor: f64,
    pub coarse_keep: usize,
    /// Rounds of `coarse_keep` coarse places at most: the next round's places are searched
    /// only when every candidate refined in the rounds before failed.
    pub coarse_rounds: usize,
    /// Refine the best this many distinct candidates in turn until one succeeds.
    pub refine_tries: usize,
    /// Score each candidate at every sideways shift of its render that a turn of up to half
    /// a yaw step (of the coarse grid's, when coarse-to-fine) makes, and turn it to the
    /// best: the NCC peak in yaw is a few degrees wide, narrower than the grid's step, so a
    /// grid scored at its own yaws alone can straddle the truth.
    pub yaw_shifts: bool,
    /// NCC on the images with their local brightness and contrast taken out, in windows of
    /// this radius (pixels of the reduced size; 0: on the luma itself). On the luma the
    /// revisit's other sun, which lights the other side of the street, made the street seen
    /// from its other end score above the truth.
    pub local_radius: u32,
    pub seed: u64,
}

/// Where a search looks around its prior: ±`range_xy` metres in steps of `step_xy`, and
/// ±`yaw_range_deg` in steps of `step_yaw_deg` (what a tracker's first search and its
/// recovery each choose; the rest of [`SearchConfig`] belongs to the relocalizer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchArea {
    pub range_xy: f64,
    pub step_xy: f64,
    pub yaw_range_deg: f64,
    pub step_yaw_deg: f64,
}

impl SearchConfig {
    pub fn area(&self) -> SearchArea {
        SearchArea {
            range_xy: self.range_xy,
            step_xy: self.step_xy,
            yaw_range_deg: self.yaw_range_deg,
            step_yaw_deg: self.step_yaw_deg,
        }
    }

    /// These settings over `area`.
    pub fn over(&self, area: SearchArea) -> SearchConfig {
        SearchConfig {
            range_xy: area.range_xy,
            step_xy: area.step_xy,
            yaw_range_deg: area.yaw_range_deg,
            step_yaw_deg: area.step_yaw_deg,
            ..self.clone()
        }
    }
}

impl Default for SearchConfig {
    fn default() -> Self {
        SearchConfig {
            range_xy: 15.0,
            step_xy: 2.0,
            step_yaw_deg: 10.0,
            yaw_range_deg: 180.0,
            downsample: 8,
            batch: 4,
            early_fraction: 0.2,
            early_ncc: 0.2,
            coarse_to_fine: false,
            coarse_factor: 2.0,
            coarse_keep: 5,
            coarse_rounds: 4,
            refine_tries: 5,
            yaw_shifts: true,
            local_radius: 3,
            seed: 1,
        }
    }
}

/// The sideways shift, in pixels of `small`, that a turn of half the search's yaw step
/// makes (of the coarse grid's step for `coarse`; 12.5 degrees at most, as a shift stands
/// for a turn only near the image centre); 0 without `yaw_shifts` or with a single yaw.
pub fn yaw_shift_px(search: &SearchConfig, small: &PinholeCamera, coarse: bool) -> u32 {
    if !search.yaw_shifts || search.step_yaw_deg >= 360.0 {
        return 0;
    }
    let step = if coarse {
        search.step_yaw_deg * search.coarse_factor
    } else {
        search.step_yaw_deg
    };
    let half = (step / 2.0).min(12.5).to_radians();
    ((small.fx * half.tan()).round() as u32).min(small.width / 4)
}

/// Metres beyond the search's range that its cameras may stand from the stand-in's centre
/// (a candidate turned to its best shift stays where it was; this is room for the
/// refinement's first step).
const STAND_IN_MARGIN_M: f64 = 1.0;

/// The nearest distance the stand-in's cells are sized for: what lies nearer than a metre
/// to a search camera is kept at a metre's pixel (a room's walls, a car's road below it).
const STAND_IN_NEAR_M: f64 = 1.0;

/// The submap as the search renders it (`small`: the search's reduced camera), for cameras
/// within the search's range (`range_xy`) and a metre (`STAND_IN_MARGIN_M`) of `centre`:
/// Gaussians smaller than what one of its pixels spans at their distance merged, cell by cell
/// (`splat::lod`). A render's cost is set by its Gaussians, not its pixels, so the search's
/// 1/8-size renders paid nearly what full-size ones do.
pub fn stand_in(
    gaussians: &[Gaussian],
    range_xy: f64,
    small: &PinholeCamera,
    centre: [f64; 2],
) -> Vec<Gaussian> {
    let detail = Detail {
        centre,
        radians_per_px: 1.0 / small.fx.max(small.fy),
        slack_m: range_xy + STAND_IN_MARGIN_M,
        near_m: STAND_IN_NEAR_M,
    };
    coarsen(gaussians, &detail)
}
