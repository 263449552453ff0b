//! The budget controller: before a frame would miss its deadline, tracking gets cheaper
//! (smaller frames and keyframes); when there is slack again it gets its quality back.
//! It steps along an ordered list of levels, best first, from the latency of the frames it
//! has seen: one step down as soon as a frame uses more than `degrade_at` of its deadline
//! (two when it missed it, so that a sudden load costs few misses), one step up after
//! `restore_after` frames in a row under `restore_below`.

use serde::{Deserialize, Serialize};

/// One level of the budget: frames and keyframes at 1/`downsample` of the camera's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Level {
    pub downsample: u32,
}

/// The budget's levels and thresholds: fixed ([`super::method`]), not configured.
#[derive(Debug, Clone)]
pub struct BudgetConfig {
    /// Levels, best first.
    pub levels: Vec<Level>,
    /// Fraction of the deadline above which the next frame degrades.
    pub degrade_at: f64,
    /// Fraction of the deadline below which frames count as slack.
    pub restore_below: f64,
    pub restore_after: u32,
}

impl Default for BudgetConfig {
    fn default() -> Self {
        let l = |downsample| Level { downsample };
        BudgetConfig {
            // Full size, then half. A camera wide enough to refine its relocalizations at
            // half size tracks at half size only (`Method::for_camera`: full size matched
            // worse); a smaller one steps down to half where the machine cannot keep full
            // size within the deadline. Not further: at quarter size the revisit drive's
            // frames matched their keyframes 37-58 times, 14-23 PnP inliers, and the track
            // was lost.
            levels: vec![l(1), l(2)],
            degrade_at: 0.8,
            restore_below: 0.45,
            restore_after: 10,
        }
    }
}

pub struct Budget {
    cfg: BudgetConfig,
    level: usize,
    slack_frames: u32,
}

impl Budget {
    /// An empty level list is refused by the configuration check, so `levels` has one.
    pub fn new(cfg: BudgetConfig) -> Budget {
        Budget {
            cfg,
            level: 0,
            slack_frames: 0,
        }
    }

    pub fn level(&self) -> Level {
        self.cfg.levels[self.level.min(self.cfg.levels.len() - 1)]
    }

    pub fn index(&self) -> usize {
        self.level
    }

    /// After a frame: `used` is its latency as a fraction of the deadline.
    pub fn observe(&mut self, used: f64) {
        let last = self.cfg.levels.len() - 1;
        if used > self.cfg.degrade_at {
            let steps = if used > 1.0 { 2 } else { 1 };
            self.level = (self.level + steps).min(last);
            self.slack_frames = 0;
        } else if used < self.cfg.restore_below {
            self.slack_frames += 1;
            if self.slack_frames >= self.cfg.restore_after && self.level > 0 {
                self.level -= 1;
                self.slack_frames = 0;
            }
        } else {
            self.slack_frames = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degrades_at_once_and_restores_after_sustained_slack() {
        let cfg = BudgetConfig {
            levels: (1..=6).map(|downsample| Level { downsample }).collect(),
            ..BudgetConfig::default()
        };
        let mut b = Budget::new(cfg.clone());
        b.observe(0.9);
        assert_eq!(b.index(), 1);
        b.observe(1.2);
        assert_eq!(b.index(), 3, "a miss steps down two levels");
        for _ in 0..9 {
            b.observe(0.2);
        }
        assert_eq!(b.index(), 3, "nine slack frames are not enough");
        b.observe(0.6);
        b.observe(0.2);
        assert_eq!(b.index(), 3, "a busy frame restarts the count");
        for _ in 0..10 {
            b.observe(0.2);
        }
        assert_eq!(b.index(), 2);
        for _ in 0..100 {
            b.observe(5.0);
        }
        assert_eq!(b.level(), *cfg.levels.last().unwrap());
    }
}
