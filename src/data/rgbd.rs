//! The 7-Scenes RGB-D layout (`tests/data/7scenes-chess`): `frame-XXXXXX.color.jpg`,
//! `frame-XXXXXX.depth.png` (u16 millimetres, 0 and 65535 = none), `frame-XXXXXX.pose.txt`
//! (4x4 camera-to-world, OpenCV camera axes) and `camera-intrinsics.txt` (3x3 K).
//! Depth stands in for the LiDAR, so the whole pipeline runs on real images.

use std::path::{Path, PathBuf};

use nalgebra::{Vector2, Vector3};

use super::image::{read_depth_mm, read_rgb, DepthImage, RgbImage};
use super::text::{check_rotation, numbers, se3_from_4x4};
use super::{read_text, DataError, DataResult};
use crate::geom::{CameraToWorld, PinholeCamera};

pub const INVALID_DEPTH: u16 = 65535;

pub struct RgbdFrame {
    pub index: u32,
    pub cam_to_world: CameraToWorld,
}

pub struct RgbdDataset {
    pub root: PathBuf,
    pub camera: PinholeCamera,
    pub frames: Vec<RgbdFrame>,
}

fn read_matrix(path: &Path, rows: usize) -> DataResult<Vec<f64>> {
    let text = read_text(path)?;
    let mut v = Vec::new();
    let mut seen = 0;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let row = numbers(path, i + 1, line)?;
        if row.len() != rows {
            return Err(DataError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: format!("expected {rows} numbers, found {}", row.len()),
            });
        }
        v.extend(row);
        seen += 1;
    }
    if seen != rows {
        return Err(DataError::format(
            path,
            format!("expected {rows} rows, found {seen}"),
        ));
    }
    Ok(v)
}

impl RgbdDataset {
    /// Opens the folder; frames are those with a pose file, in `range` when given.
    pub fn open(
        root: &Path,
        range: Option<std::ops::RangeInclusive<u32>>,
    ) -> DataResult<RgbdDataset> {
        let k_path = root.join("camera-intrinsics.txt");
        let k = read_matrix(&k_path, 3)?;
        let k = nalgebra::Matrix3::from_row_slice(&k);
        let probe = read_rgb(&Self::color_path_in(root, Self::first_index(root)?), None)?;
        let camera = PinholeCamera::from_opencv(&k, probe.width, probe.height);
        let mut indices: Vec<u32> = std::fs::read_dir(root)
            .map_err(|e| DataError::io(root, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.strip_prefix("frame-")?
                    .strip_suffix(".pose.txt")?
                    .parse()
                    .ok()
            })
            .filter(|i| range.as_ref().is_none_or(|r| r.contains(i)))
            .collect();
        indices.sort_unstable();
        let mut frames = Vec::with_capacity(indices.len());
        for index in indices {
            let path = root.join(format!("frame-{index:06}.pose.txt"));
            let m = read_matrix(&path, 4)?;
            let pose = se3_from_4x4(&m);
            check_rotation(
                &path,
                1,
                &nalgebra::Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]),
            )?;
            frames.push(RgbdFrame {
                index,
                cam_to_world: CameraToWorld(pose),
            });
        }
        Ok(RgbdDataset {
            root: root.to_path_buf(),
            camera,
            frames,
        })
    }

    fn first_index(root: &Path) -> DataResult<u32> {
        std::fs::read_dir(root)
            .map_err(|e| DataError::io(root, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name()
                    .to_string_lossy()
                    .strip_prefix("frame-")?
                    .strip_suffix(".color.jpg")?
                    .parse()
                    .ok()
            })
            .min()
            .ok_or_else(|| DataError::format(root, "no frame-XXXXXX.color.jpg in the folder"))
    }

    fn color_path_in(root: &Path, index: u32) -> PathBuf {
        root.join(format!("frame-{index:06}.color.jpg"))
    }

    pub fn color_path(&self, index: u32) -> PathBuf {
        Self::color_path_in(&self.root, index)
    }

    pub fn depth_path(&self, index: u32) -> PathBuf {
        self.root.join(format!("frame-{index:06}.depth.png"))
    }

    fn size(&self) -> Option<(u32, u32)> {
        Some((self.camera.width, self.camera.height))
    }

    pub fn load_color(&self, index: u32) -> DataResult<RgbImage> {
        read_rgb(&self.color_path(index), self.size())
    }

    pub fn load_depth(&self, index: u32) -> DataResult<DepthImage> {
        read_depth_mm(&self.depth_path(index), self.size(), INVALID_DEPTH)
    }

    /// The depth image as camera-frame points, every `stride`-th pixel: the LiDAR stand-in.
    pub fn depth_points(&self, index: u32, stride: u32) -> DataResult<Vec<Vector3<f64>>> {
        let depth = self.load_depth(index)?;
        let stride = stride.max(1);
        let mut out = Vec::new();
        for y in (0..depth.height).step_by(stride as usize) {
            for x in (0..depth.width).step_by(stride as usize) {
                let z = depth.data[(y * depth.width + x) as usize] as f64;
                if z > 0.0 {
                    let uv: Vector2<f64> = PinholeCamera::pixel_centre(x, y);
                    out.push(self.camera.unproject(&uv, z));
                }
            }
        }
        Ok(out)
    }
}
