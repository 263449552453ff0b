//! A drive to replay or evaluate: the frames of a KITTI-360 sequence (by default the
//! manifest's query drive) or of a 7-Scenes RGB-D sequence, each with its time and its
//! ground-truth pose, and their images on demand.

use std::path::Path;

use super::image::RgbImage;
use super::kitti360::Kitti360;
use super::manifest::{parse_range, Manifest};
use super::rgbd::RgbdDataset;
use super::{DataError, DataResult};
use crate::geom::{CameraToWorld, PinholeCamera, Se3};

/// 7-Scenes was recorded at 30 Hz and its frames carry no time stamps.
pub const RGBD_RATE_HZ: f64 = 30.0;

pub enum Drive {
    Kitti(Box<Kitti360>),
    Rgbd(RgbdDataset),
}

#[derive(Debug, Clone, Copy)]
pub struct DriveFrame {
    pub index: u32,
    /// Seconds; the image time where the dataset has one.
    pub timestamp: f64,
    pub cam_to_world: CameraToWorld,
}

impl Drive {
    /// `frames` (a-b) of the dataset at `root`; by default the manifest's query drive, or
    /// every RGB-D frame.
    pub fn open(root: &Path, rgbd: bool, frames: Option<&str>) -> DataResult<Drive> {
        let range = |f: &str| parse_range(f).map_err(|m| DataError::format(root, m));
        if rgbd {
            let r = frames.map(range).transpose()?;
            return Ok(Drive::Rgbd(RgbdDataset::open(root, r)?));
        }
        let m = Manifest::read(root)?;
        let frames = match frames {
            Some(f) => f.to_string(),
            None => m
                .drives
                .get("query")
                .map(|d| d.frames.clone())
                .ok_or_else(|| {
                    DataError::format(
                        root,
                        "the manifest names no query drive: give the frames (a-b)",
                    )
                })?,
        };
        let d = Kitti360::open(root, &m.sequence, Some(range(&frames)?))?;
        Ok(Drive::Kitti(Box::new(d)))
    }

    pub fn camera(&self) -> PinholeCamera {
        match self {
            Drive::Kitti(d) => d.camera(),
            Drive::Rgbd(d) => d.camera,
        }
    }

    /// Each posed frame, in order.
    /// The rig's rectified camera 0 to its vehicle frame, where the dataset has a rig
    /// (KITTI-360's `calib_cam_to_pose.txt`; a hand-held RGB-D camera has none).
    pub fn camera_to_vehicle(&self) -> Option<Se3> {
        match self {
            Drive::Kitti(k) => Some(k.calibration.camera_to_vehicle()),
            Drive::Rgbd(_) => None,
        }
    }

    pub fn frames(&self) -> Vec<DriveFrame> {
        match self {
            Drive::Kitti(d) => d
                .frames
                .iter()
                .map(|f| DriveFrame {
                    index: f.index,
                    timestamp: f.image_timestamp.unwrap_or(f.index as f64 * 0.1),
                    cam_to_world: f.cam_to_world,
                })
                .collect(),
            Drive::Rgbd(d) => d
                .frames
                .iter()
                .map(|f| DriveFrame {
                    index: f.index,
                    timestamp: f.index as f64 / RGBD_RATE_HZ,
                    cam_to_world: f.cam_to_world,
                })
                .collect(),
        }
    }

    pub fn image(&self, index: u32) -> DataResult<RgbImage> {
        match self {
            Drive::Kitti(d) => d.load_image(index),
            Drive::Rgbd(d) => d.load_color(index),
        }
    }
}
