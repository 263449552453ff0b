//! The tracker's configuration (`--config track.toml`): the deadline, the rig's physical
//! facts, the prior's error and how frames come and go. Each field is defaulted, so a file
//! names only what it changes; `--print-config` prints them all. How the tracker works is
//! not configured: it is fixed for the platform ([`super::method`]).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::unix::SocketAccess;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Each frame's pose must leave within this of the frame's arrival, milliseconds.
    pub deadline_ms: f64,
    /// Features for refinement and relocalization: sift, orb or xfeat.
    pub features: String,
    /// The XFeat backbone (ONNX), when `features = "xfeat"`.
    pub model: PathBuf,
    /// Frames the publisher may fall behind before outputs are counted as unpublished.
    pub publish_queue: usize,
    /// Seconds between metric log lines (0: only at exit).
    pub metrics_every_s: f64,
    /// The rig's physical facts that no calibration file holds.
    pub rig: RigConfig,
    /// How far the first frame's prior may be off.
    pub prior: PriorConfig,
    pub replay: ReplayConfig,
    /// The frame and pose sockets' mode and the uids allowed to connect.
    pub socket: SocketAccess,
}

/// The rig's facts beside its calibration (where the camera sits on the vehicle comes from
/// the dataset's `calib_cam_to_pose.txt`, the platform from the map).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// The camera's height above the road, metres (0: not held to the road). The map's
    /// road under a measured pose is then a second measure of its height, far better than
    /// PnP's on a straight street, where up and down trades against pitch. The photometric
    /// alignment leaves out what lies within [`ROAD_CLEARANCE_M`] of the road: another sun
    /// casts the facades' shadows elsewhere on it.
    pub camera_height_m: f64,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            camera_height_m: 0.0,
        }
    }
}

/// The bound on the prior's error (a car's GNSS fix and heading, say): the first frame's
/// search covers it, and a replay without `--prior` draws its prior uniformly within it.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorConfig {
    /// Metres, in x and y each.
    pub error_m: f64,
    /// Degrees of heading.
    pub error_deg: f64,
}

impl PriorConfig {
    /// A prior that is the true pose (tests and benches): the first search is one render.
    pub const EXACT: PriorConfig = PriorConfig {
        error_m: 0.0,
        error_deg: 0.0,
    };
}

impl Default for PriorConfig {
    fn default() -> Self {
        PriorConfig {
            error_m: 1.0,
            error_deg: 5.0,
        }
    }
}

/// A search grid: ±`range_m` in x and y in steps of `step_m`, ±`yaw_range_deg` in steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchBox {
    pub range_m: f64,
    pub step_m: f64,
    pub yaw_range_deg: f64,
    pub step_yaw_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Seeds the prior drawn within `prior`'s error, and the searches' random order.
    pub seed: u64,
    /// Replay speed against the recorded timestamps.
    pub speed: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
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
            publish_queue: 256,
            metrics_every_s: 10.0,
            rig: RigConfig::default(),
            prior: PriorConfig::default(),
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
        let p = self.prior;
        if !(p.error_m >= 0.0
            && p.error_m.is_finite()
            && p.error_deg >= 0.0
            && p.error_deg <= 180.0)
        {
            return Err(format!(
                "prior: error_m = {}, error_deg = {}: expected metres and degrees, 0 or more \
                 (degrees at most 180)",
                p.error_m, p.error_deg
            ));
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
    use crate::scratch::ScratchDir;

    #[test]
    fn the_printed_defaults_read_back_and_mistakes_are_named() {
        let text = TrackConfig::default().to_toml();
        let back: TrackConfig = toml::from_str(&text).unwrap();
        assert_eq!(back.to_toml(), text);
        // The deadline, the rig, the prior and the I/O: no tuning.
        let fields = text.lines().filter(|l| l.contains(" = ")).count();
        assert!((10..=15).contains(&fields), "{fields} fields:\n{text}");
        let dir = ScratchDir::new("cfg").unwrap();
        let p = dir.join("track.toml");
        std::fs::write(&p, "deadline_ms = 50\n[prior]\nerror_m = -1\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("track.toml") && e.contains("error_m = -1"),
            "{e}"
        );
        std::fs::write(&p, "deadline = 50\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field") && e.contains("deadline"), "{e}");
        std::fs::write(&p, "[rig]\ncamera_height_m = -1\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("rig.camera_height_m = -1"), "{e}");
        // The noise knobs the filter replaced are gone, and so is the method's tuning.
        for gone in ["min_inliers = 20\n", "[budget]\ndegrade_at = 0.5\n"] {
            std::fs::write(&p, gone).unwrap();
            let e = TrackConfig::read(&p).unwrap_err().to_string();
            assert!(e.contains("unknown field"), "{gone}: {e}");
        }
        std::fs::write(&p, "[motion]\nposition_noise_m = 0.08\n").unwrap();
        let e = TrackConfig::read(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field") && e.contains("motion"), "{e}");
        std::fs::write(&p, "deadline_ms = 50\n").unwrap();
        assert_eq!(TrackConfig::read(&p).unwrap().deadline_ms, 50.0);
        std::fs::remove_dir_all(&dir).ok();
    }
}
