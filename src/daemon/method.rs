//! How the tracker works: the thresholds, the searches' grids, the keyframe trigger and the
//! budget's levels. None of it is read from a file. Each value was measured (the comments
//! say where) and is fixed for a platform, a car or a hand-held camera, which the map names.
//! The configuration file holds only the deadline and the rig's physical facts
//! ([`super::config`]).

use super::budget::BudgetConfig;
use super::config::{PriorConfig, SearchBox};
use super::motion::Platform;
use crate::loc::keyframe::KeyframeTrigger;

#[derive(Debug, Clone)]
pub struct Method {
    /// Keypoints a frame's extractor keeps.
    pub max_keypoints: usize,
    /// A tracked frame needs at least this many PnP inliers, and its pose must pass the
    /// motion filter's chi-square test against the prediction ([`super::motion`]).
    pub min_inliers: usize,
    /// Photometric alignments after PnP (0: PnP's pose is the measurement). A tracked frame
    /// aligns to its keyframe's image; a relocalization renders at the refined pose.
    pub align_renders: u32,
    /// How long the track coasts on the filter's prediction without a measurement before it
    /// counts as lost and the tracker searches (seconds); a search's centre is the
    /// prediction carried on for at most this long.
    pub max_coast_s: f64,
    /// When tracking makes a new keyframe (between frames) to match frames against.
    pub keyframe: KeyframeTrigger,
    /// The search that recovers a lost track, around the prediction. The first frame's
    /// search has the same steps over the prior's error ([`Method::init_search`]).
    pub recover_search: SearchBox,
    /// NCC renders of the searches at 1/n size.
    pub search_downsample: u32,
    /// Submap radius, metres, and how far the pose may move from the submap's centre before
    /// a new submap is selected (off the tracking thread).
    pub submap_radius: f64,
    pub reselect_distance: f64,
    pub budget: BudgetConfig,
}

impl Method {
    pub fn of(platform: Platform) -> Method {
        // A step is the refinement's reach: from a car's camera, the street's facades lie
        // 5-30 m away and PnP converges from 1 m and 5 degrees off (docs/tracker.md); from a
        // hand-held camera a room's walls lie 1-4 m away, so a tenth of it. A hand-held
        // camera's heading is not searched: it turns every way alike, and a yaw grid alone
        // would not cover it.
        let (step_m, yaw_range_deg) = match platform {
            Platform::Car => (1.0, 5.0),
            Platform::Handheld => (0.1, 0.0),
        };
        Method {
            max_keypoints: 1024,
            min_inliers: 25,
            // On the whole revisit drive, seeds 1-3: APE 0.0966, 0.0624, 0.0945 m with one
            // alignment, 0.0972, 0.0865, 0.1083 m with PnP alone (docs/experiments.md).
            align_renders: 1,
            // A car covers 10-20 m in a second, so its prediction leaves the reach of a
            // step-wide search after about one; a hand-held camera turns faster than it
            // moves, and its prediction is degrees off within a third of a second.
            max_coast_s: match platform {
                Platform::Car => 1.0,
                Platform::Handheld => 0.3,
            },
            keyframe: KeyframeTrigger::default(),
            recover_search: SearchBox {
                range_m: step_m,
                step_m,
                yaw_range_deg,
                step_yaw_deg: SEARCH_STEP_YAW_DEG,
            },
            search_downsample: 8,
            // Three of the bake's 120 m submaps around a car; a room is far smaller than
            // either radius, so it is all gathered.
            submap_radius: 150.0,
            reselect_distance: 40.0,
            budget: BudgetConfig::default(),
        }
    }

    /// A relocalization of a `width`-pixel camera refines at the budget's smallest level
    /// that keeps [`MIN_REFINE_WIDTH`]. Its seconds are the walk behind it (the frames held
    /// one a second, [`super`]): at full size on lavapipe the revisit drive's first
    /// relocalization took 7-8 s, and the walk through its held frames reached the turn
    /// before it caught up, where a second's prediction is 30 degrees off. The track
    /// refines at the budget's sizes after it.
    pub fn refine_downsample(&self, width: u32) -> u32 {
        self.budget
            .levels
            .iter()
            .map(|l| l.downsample.max(1))
            .filter(|&d| width / d >= MIN_REFINE_WIDTH)
            .max()
            .unwrap_or(1)
    }

    /// This method for a `width`-pixel camera: frames and keyframes are tracked at the size
    /// the relocalization refines at, or smaller, never larger. The larger size matched
    /// worse on both kinds of data: on 7-Scenes frames 600-720 (the hand-held map, 640x480
    /// against 320x240) 28 frames tracked, 23 coasting and 5 lost against 56 tracked and 4
    /// coasting, at half the PnP inliers (RANSAC's 3 pixels are twice as tight, and the
    /// map's full-size detail is blur); on the whole revisit drive at 1408x376 the APE was
    /// 0.0515, 0.0737, 0.0527 m against 0.0468, 0.0467, 0.0490 m at 704x188 (seeds 1-3;
    /// docs/results.md).
    pub fn for_camera(mut self, width: u32) -> Method {
        let finest = self.refine_downsample(width);
        self.budget.levels.retain(|l| l.downsample.max(1) >= finest);
        self
    }

    /// The first frame's search: the recovery's steps, over the prior's error rounded to
    /// whole steps (a grid point within half a step of every pose the prior allows).
    pub fn init_search(&self, prior: &PriorConfig) -> SearchBox {
        let s = self.recover_search;
        let whole = |error: f64, step: f64| (error / step).round() * step;
        SearchBox {
            range_m: whole(prior.error_m, s.step_m),
            yaw_range_deg: if s.yaw_range_deg > 0.0 {
                whole(prior.error_deg, s.step_yaw_deg)
            } else {
                0.0
            },
            ..s
        }
    }
}

/// The narrowest image a relocalization refines at, pixels: 7-Scenes' 640x480 refines at
/// 320x240 (frames 500-560: 31 of 31 posed), while the daemon tests' 160x96 street at 80x48
/// found too few inliers to relocalize.
const MIN_REFINE_WIDTH: u32 = 320;

/// The searches' yaw step, degrees: PnP converges from 5 degrees off on the revisit drive.
const SEARCH_STEP_YAW_DEG: f64 = 5.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_relocalization_refines_at_half_size_unless_that_is_too_small() {
        let car = Method::of(Platform::Car);
        assert_eq!(car.refine_downsample(1408), 2);
        assert_eq!(car.refine_downsample(640), 2);
        assert_eq!(car.refine_downsample(639), 1);
        assert_eq!(car.refine_downsample(160), 1);
    }

    #[test]
    fn frames_are_tracked_no_larger_than_the_relocalization_refines() {
        let sizes = |m: Method| {
            m.budget
                .levels
                .iter()
                .map(|l| l.downsample)
                .collect::<Vec<_>>()
        };
        let car = || Method::of(Platform::Car);
        assert_eq!(sizes(car().for_camera(1408)), [2]);
        assert_eq!(sizes(car().for_camera(640)), [2]);
        // A camera too small to refine at half size keeps both.
        assert_eq!(sizes(car().for_camera(320)), [1, 2]);
        assert_eq!(car().for_camera(1408).refine_downsample(1408), 2);
    }

    #[test]
    fn the_first_search_covers_the_prior_in_whole_steps() {
        let car = Method::of(Platform::Car);
        let gnss = PriorConfig {
            error_m: 1.0,
            error_deg: 5.0,
        };
        let b = car.init_search(&gnss);
        assert_eq!((b.range_m, b.yaw_range_deg), (1.0, 5.0));
        let b = car.init_search(&PriorConfig {
            error_m: 1.6,
            error_deg: 12.0,
        });
        assert_eq!((b.range_m, b.yaw_range_deg), (2.0, 10.0));
        // A 2 cm prior is within half a 10 cm step: no search; a hand-held heading never.
        let hand = Method::of(Platform::Handheld);
        let b = hand.init_search(&PriorConfig {
            error_m: 0.02,
            error_deg: 30.0,
        });
        assert_eq!((b.range_m, b.step_m, b.yaw_range_deg), (0.0, 0.1, 0.0));
        assert!(hand.max_coast_s < car.max_coast_s);
    }
}
