//! The tracker's configuration: every threshold and budget, in TOML (`--config track.toml`),
//! each field defaulted so a file names only what it changes; `--print-config` prints this.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::budget::BudgetConfig;
use super::unix::SocketAccess;
use crate::loc::keyframe::KeyframeTrigger;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Each frame's pose must leave within this of the frame's arrival, milliseconds.
    pub deadline_ms: f64,
    /// Features for refinement and relocalization: sift, orb or xfeat.
    pub features: String,
    /// The XFeat backbone (ONNX), when `features = "xfeat"`.
    pub model: PathBuf,
    pub max_keypoints: usize,
    /// A tracked frame needs at least this many PnP inliers, and its pose must pass the
    /// motion filter's chi-square test against the prediction ([`super::motion`]).
    pub min_inliers: usize,
    /// Photometric alignments after PnP (0: PnP's pose is the measurement). A tracked frame
    /// aligns to its keyframe's image; a relocalization renders at the refined pose. Where
    /// the camera's height is known (`rig.camera_height_m`) the alignment leaves out
    /// what lies within [`ROAD_CLEARANCE_M`] of the road: another sun casts the facades'
    /// shadows elsewhere on it.
    pub align_renders: u32,
    /// How long the track coasts on the filter's prediction without a measurement before it
    /// counts as lost and the tracker searches (seconds); a search's centre is the
    /// prediction carried on for at most this long: a prediction coasting further would
    /// leave the map.
    pub max_coast_s: f64,
    /// The rig's physical facts that no calibration file holds.
    pub rig: RigConfig,
    /// When tracking makes a new keyframe (between frames) to match frames against.
    pub keyframe: KeyframeTrigger,
    /// The first frame's search around the prior.
    pub init_search: SearchBox,
    /// The search that recovers a lost track, around the prediction.
    pub recover_search: SearchBox,
    /// NCC renders of the searches at 1/n size.
    pub search_downsample: u32,
    /// Submap radius, metres, and how far the pose may move from the submap's centre before
    /// a new submap is selected (off the tracking thread).
    pub submap_radius: f64,
    pub reselect_distance: f64,
    pub budget: BudgetConfig,
    /// Frames the publisher may fall behind before outputs are counted as unpublished.
    pub publish_queue: usize,
    /// Seconds between metric log lines (0: only at exit).
    pub metrics_every_s: f64,
    pub replay: ReplayConfig,
    /// The frame and pose sockets' mode and the uids allowed to connect.
    pub socket: SocketAccess,
}

/// The rig's facts beside its calibration (where the camera sits on the vehicle comes from
/// the dataset's `calib_cam_to_pose.txt`, the platform from the map).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// The camera's height above the road, metres (0: not held to the map's road). The map's
    /// road under a measured pose is then a second measure of its height, far better than
    /// PnP's on a straight street, where up and down trades against pitch.
    pub camera_height_m: f64,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            camera_height_m: 0.0,
        }
    }
}

/// A search grid: ±`range_m` in x and y in steps of `step_m`, ±`yaw_range_deg` in steps.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SearchBox {
    pub range_m: f64,
    pub step_m: f64,
    pub yaw_range_deg: f64,
    pub step_yaw_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Without `--prior`, the first frame's ground truth moved by uniform noise (seeded)
    /// stands in for the GPS prior.
    pub prior_noise_m: f64,
    pub prior_noise_deg: f64,
    pub seed: u64,
    /// Replay speed against the recorded timestamps.
    pub speed: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            prior_noise_m: 1.0,
            prior_noise_deg: 5.0,
            seed: 1,
            speed: 1.0,
        }
    }
}

/// What the photometric alignment leaves out above the road, metres: the road itself and
/// what stands low on it, whose shading follows the sun.
pub const ROAD_CLEARANCE_M: f64 = 1.0;

impl TrackConfig {
    /// How far below the camera the alignment keeps render points (0: all of them).
    pub fn align_max_drop_m(&self) -> f64 {
        (self.rig.camera_height_m - ROAD_CLEARANCE_M).max(0.0)
    }
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            deadline_ms: 100.0,
            features: "xfeat".into(),
            model: crate::assets::xfeat_model(),
            max_keypoints: 1024,
            min_inliers: 25,
            // On the whole revisit drive, seeds 1-3: APE 0.0966, 0.0624, 0.0945 m with one
            // alignment, 0.0972, 0.0865, 0.1083 m with PnP alone (docs/experiments.md).
            align_renders: 1,
            max_coast_s: 1.0,
            rig: RigConfig::default(),
            keyframe: KeyframeTrigger::default(),
            // The replay's prior noise (a car's GNSS fix and heading): the box covers it.
            init_search: SearchBox {
                range_m: 1.0,
                step_m: 1.0,
                yaw_range_deg: 5.0,
                step_yaw_deg: 5.0,
            },
            recover_search: SearchBox {
                range_m: 1.0,
                step_m: 1.0,
                yaw_range_deg: 5.0,
                step_yaw_deg: 5.0,
            },
            search_downsample: 8,
            submap_radius: 150.0,
            reselect_distance: 40.0,
            budget: BudgetConfig::default(),
            publish_queue: 256,
            metrics_every_s: 10.0,
            replay: ReplayConfig::default(),
            socket: SocketAccess::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

impl TrackConfig {
    pub fn read(path: &Path) -> Result<TrackConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let cfg: TrackConfig = toml::from_str(&text).map_err(|e| ConfigError::Invalid {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        cfg.check().map_err(|message| ConfigError::Invalid {
            path: path.display().to_string(),
            message,
        })?;
        Ok(cfg)
    }

    /// Values that parse but cannot work.
    pub fn check(&self) -> Result<(), String> {
        if !(self.deadline_ms.is_finite() && self.deadline_ms > 0.0) {
            return Err(format!(
                "deadline_ms = {}: expected a positive number",
                self.deadline_ms
            ));
        }
        let h = self.rig.camera_height_m;
        if !(h >= 0.0 && h.is_finite()) {
            return Err(format!(
                "rig.camera_height_m = {h}: expected metres above the road, 0 (off) or more"
            ));
        }
        if self.budget.levels.is_empty() {
            return Err("budget.levels is empty: expected at least one level".into());
        }
        if let Some(l) = self.budget.levels.iter().find(|l| l.downsample == 0) {
            return Err(format!("budget level {l:?}: downsample must be at least 1"));
        }
        for (name, s) in [
            ("init_search", &self.init_search),
            ("recover_search", &self.recover_search),
        ] {
            if !(s.step_m > 0.0
                && s.step_yaw_deg > 0.0
                && s.range_m >= 0.0
                && s.yaw_range_deg >= 0.0)
            {
                return Err(format!(
                    "{name}: steps must be positive and ranges not negative ({s:?})"
                ));
            }
        }
        if self.publish_queue == 0 || !(self.replay.speed.is_finite() && self.replay.speed > 0.0) {
            return Err("publish_queue and replay.speed must be positive".into());
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot print: {e}\n"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_printed_defaults_read_back_and_mistakes_are_named() {
        let text = TrackConfig::default().to_toml();
        let back: TrackConfig = toml::from_str(&text).unwrap();
        assert_eq!(back.to_toml(), text);
        let dir = std::env::temp_dir().join(format!("gsreloc-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("track.toml");
        std::fs::write(&p, "deadline_ms = 50\n[budget]\nlevels = []\ndegrade_at = 0.8\nrestore_below = 0.4\nrestore_after = 5\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("track.toml") && e.contains("levels is empty"),
            "{e}"
        );
        std::fs::write(&p, "deadline = 50\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field") && e.contains("deadline"), "{e}");
        std::fs::write(&p, "[rig]\ncamera_height_m = -1\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("rig.camera_height_m = -1"), "{e}");
        // The noise knobs the filter replaced are gone.
        std::fs::write(&p, "[motion]\nposition_noise_m = 0.08\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field") && e.contains("motion"), "{e}");
        std::fs::write(&p, "deadline_ms = 50\n").unwrap();
        assert_eq!(TrackConfig::read(&p).unwrap().deadline_ms, 50.0);
        std::fs::remove_dir_all(&dir).ok();
    }
}
