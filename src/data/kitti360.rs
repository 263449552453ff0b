//! KITTI-360 as published, and the synthetic town written in its layout:
//!
//! ```text
//! calibration/perspective.txt            P_rect_00, R_rect_00, S_rect_00 (and more)
//! calibration/calib_cam_to_pose.txt      image_00: 12 numbers (camera-to-IMU, 3x4)
//! calibration/calib_cam_to_velo.txt      12 numbers (camera-to-LiDAR, 3x4)
//! data_poses/<seq>/poses.txt             frame + 12 numbers (IMU-to-world, 3x4)
//! data_poses/<seq>/cam0_to_world.txt     frame + 16 numbers (rectified camera 0 to world)
//! data_2d_raw/<seq>/image_00/data_rect/<10 digits>.png, image_00/timestamps.txt
//! data_3d_raw/<seq>/velodyne_points/data/<10 digits>.bin (f32 x y z reflectance), timestamps.txt
//! data_2d_semantics/train/<seq>/image_00/semantic/<10 digits>.png (label ids)
//! ```
//! Frames without a pose are skipped, as the devkit does. Images and scans load on demand.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix3x4};

use super::image::{read_gray, read_rgb, GrayImage, RgbImage};
use super::text::{check_rotation, exactly, matrix3, rotation_of_3x4, se3_from_3x4, se3_from_4x4};
use super::{read_text, DataError, DataResult};
use crate::geom::kitti360::{cam0_to_world, velo_to_rect_cam0};
use crate::geom::{CameraToWorld, PinholeCamera, Se3};

/// KITTI-360 semantic label ids used here.
pub mod labels {
    pub const ROAD: u8 = 7;
    pub const SIDEWALK: u8 = 8;
    pub const BUILDING: u8 = 11;
    pub const POLE: u8 = 17;
    pub const TRAFFIC_SIGN: u8 = 20;
    pub const VEGETATION: u8 = 21;
    pub const TERRAIN: u8 = 22;
    pub const SKY: u8 = 23;
    pub const PERSON: u8 = 24;
    pub const RIDER: u8 = 25;
    pub const CAR: u8 = 26;
    pub const TRUCK: u8 = 27;
    pub const BUS: u8 = 28;
    pub const CARAVAN: u8 = 29;
    pub const TRAILER: u8 = 30;
    pub const TRAIN: u8 = 31;
    pub const MOTORCYCLE: u8 = 32;
    pub const BICYCLE: u8 = 33;

    /// Classes that may move between drives, masked out of maps.
    pub fn is_movable(id: u8) -> bool {
        matches!(
            id,
            PERSON | RIDER | CAR | TRUCK | BUS | CARAVAN | TRAILER | TRAIN | MOTORCYCLE | BICYCLE
        )
    }
}

/// The calibration of camera 0 and the LiDAR.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub p_rect_00: Matrix3x4<f64>,
    pub r_rect_00: Matrix3<f64>,
    /// Rectified image size (S_rect_00), width x height.
    pub image_size: (u32, u32),
    /// Unrectified camera 0 to the IMU/GPS frame.
    pub cam_to_pose: Se3,
    /// Unrectified camera 0 to the LiDAR.
    pub cam_to_velo: Se3,
}

impl Calibration {
    pub fn read(root: &Path) -> DataResult<Calibration> {
        let dir = root.join("calibration");
        let (p_rect_00, r_rect_00, image_size) = read_perspective(&dir.join("perspective.txt"))?;
        let cam_to_pose = read_cam_to_pose(&dir.join("calib_cam_to_pose.txt"))?;
        let cam_to_velo = read_cam_to_velo(&dir.join("calib_cam_to_velo.txt"))?;
        Ok(Calibration {
            p_rect_00,
            r_rect_00,
            image_size,
            cam_to_pose,
            cam_to_velo,
        })
    }

    /// The rectified camera 0 (pixel centres at integer + 0.5, see `geom::camera`).
    pub fn camera(&self) -> PinholeCamera {
        let k = self.p_rect_00.fixed_view::<3, 3>(0, 0).into_owned();
        PinholeCamera::from_opencv(&k, self.image_size.0, self.image_size.1)
    }

    /// Rectified camera 0 to the vehicle: the IMU/GPS frame (the point the car turns
    /// about), its axes turned to the camera's convention (x right, y down, z forward; the
    /// IMU's are x forward, y left, z up).
    pub fn camera_to_vehicle(&self) -> Se3 {
        let imu_to_vehicle = Se3::from_rt(
            Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0),
            nalgebra::Vector3::zeros(),
        );
        let unrect_from_rect = Se3::from_rt(self.r_rect_00.transpose(), nalgebra::Vector3::zeros());
        imu_to_vehicle
            .compose(&self.cam_to_pose)
            .compose(&unrect_from_rect)
    }

    /// LiDAR to rectified camera 0.
    pub fn velo_to_cam(&self) -> Se3 {
        velo_to_rect_cam0(&self.cam_to_velo, &self.r_rect_00)
    }
}

/// `key: numbers` lines, as perspective.txt and calib_cam_to_pose.txt hold them.
fn keyed_lines(path: &Path) -> DataResult<BTreeMap<String, (usize, String)>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let Some((key, rest)) = line.split_once(':') else {
            return Err(DataError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: "expected `key: numbers`".into(),
            });
        };
        out.insert(key.trim().to_string(), (i + 1, rest.to_string()));
    }
    Ok(out)
}

fn keyed<'a>(
    path: &Path,
    lines: &'a BTreeMap<String, (usize, String)>,
    key: &str,
) -> DataResult<&'a (usize, String)> {
    lines
        .get(key)
        .ok_or_else(|| DataError::format(path, format!("no `{key}:` line")))
}

/// P_rect_00, R_rect_00 and the rectified image size S_rect_00.
type Perspective = (Matrix3x4<f64>, Matrix3<f64>, (u32, u32));

fn read_perspective(path: &Path) -> DataResult<Perspective> {
    let lines = keyed_lines(path)?;
    let (line, p) = keyed(path, &lines, "P_rect_00")?;
    let p = exactly(path, *line, p, 12, "P_rect_00")?;
    let (line, r) = keyed(path, &lines, "R_rect_00")?;
    let r_line = *line;
    let r = matrix3(&exactly(path, r_line, r, 9, "R_rect_00")?);
    check_rotation(path, r_line, &r)?;
    let (line, s) = keyed(path, &lines, "S_rect_00")?;
    let s = exactly(path, *line, s, 2, "S_rect_00")?;
    if s[0] < 1.0 || s[1] < 1.0 || s[0].fract() != 0.0 || s[1].fract() != 0.0 {
        return Err(DataError::Parse {
            path: path.display().to_string(),
            line: *line,
            message: format!("S_rect_00 {} x {} is not an image size", s[0], s[1]),
        });
    }
    Ok((Matrix3x4::from_row_slice(&p), r, (s[0] as u32, s[1] as u32)))
}

fn rigid_3x4(path: &Path, line: usize, fields: &str, what: &str) -> DataResult<Se3> {
    let v = exactly(path, line, fields, 12, what)?;
    check_rotation(path, line, &rotation_of_3x4(&v))?;
    Ok(se3_from_3x4(&v))
}

fn read_cam_to_pose(path: &Path) -> DataResult<Se3> {
    let lines = keyed_lines(path)?;
    let (line, v) = keyed(path, &lines, "image_00")?;
    rigid_3x4(path, *line, v, "image_00 camera-to-pose")
}

fn read_cam_to_velo(path: &Path) -> DataResult<Se3> {
    let text = read_text(path)?;
    let (i, line) = text
        .lines()
        .enumerate()
        .find(|(_, l)| !l.trim().is_empty())
        .ok_or_else(|| DataError::format(path, "the file is empty"))?;
    rigid_3x4(path, i + 1, line, "camera-to-velodyne")
}

/// `frame numbers...` lines (poses.txt, cam0_to_world.txt): frame -> (line, numbers).
fn framed_lines(path: &Path, n: usize, what: &str) -> DataResult<BTreeMap<u32, (usize, Vec<f64>)>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let (frame, rest) = line.split_once(char::is_whitespace).unwrap_or((line, ""));
        let frame: u32 = frame.parse().map_err(|_| DataError::Parse {
            path: path.display().to_string(),
            line: line_no,
            message: format!("`{frame}` is not a frame number"),
        })?;
        let v = exactly(path, line_no, rest, n, what)?;
        out.insert(frame, (line_no, v));
    }
    Ok(out)
}

/// Timestamps `YYYY-MM-DD HH:MM:SS.fffffffff`, one per frame index, as seconds since the epoch.
pub fn read_timestamps(path: &Path) -> DataResult<Vec<f64>> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            parse_timestamp(l.trim()).ok_or_else(|| DataError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: format!(
                    "`{}` is not a timestamp YYYY-MM-DD HH:MM:SS.fffffffff",
                    l.trim()
                ),
            })
        })
        .collect()
}

/// Days from 1970-01-01 to a civil date (proleptic Gregorian).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146097 + doe - 719468
}

pub fn parse_timestamp(s: &str) -> Option<f64> {
    let (date, time) = s.split_once(' ')?;
    let mut d = date.split('-').map(|p| p.parse::<i64>().ok());
    let (y, mo, da) = (d.next()??, d.next()??, d.next()??);
    let mut t = time.split(':');
    let (h, mi) = (
        t.next()?.parse::<i64>().ok()?,
        t.next()?.parse::<i64>().ok()?,
    );
    let sec: f64 = t.next()?.parse().ok()?;
    if !(1..=12).contains(&mo)
        || !(1..=31).contains(&da)
        || !(0..24).contains(&h)
        || !(0..60).contains(&mi)
        || !(0.0..61.0).contains(&sec)
    {
        return None;
    }
    Some((days_from_civil(y, mo, da) * 86400 + h * 3600 + mi * 60) as f64 + sec)
}

/// Formats seconds since the epoch as KITTI-360 does.
pub fn format_timestamp(t: f64) -> String {
    let days = (t / 86400.0).floor() as i64;
    let rem = t - days as f64 * 86400.0;
    // Civil date from days (inverse of days_from_civil).
    let z = days + 719468;
    let era = z.div_euclid(146097);
    let doe = z - era * 146097;
    let yoe = (doe - doe / 1460 + doe / 36524 - doe / 146096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    let h = (rem / 3600.0).floor();
    let mi = ((rem - h * 3600.0) / 60.0).floor();
    let s = rem - h * 3600.0 - mi * 60.0;
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{s:012.9}",
        h as i64, mi as i64
    )
}

/// One posed frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub index: u32,
    pub imu_to_world: Se3,
    /// Rectified camera 0 to world: from cam0_to_world.txt when present, else computed.
    pub cam_to_world: CameraToWorld,
    pub image_timestamp: Option<f64>,
    pub scan_timestamp: Option<f64>,
}

/// A KITTI-360 sequence, or a range of it.
pub struct Kitti360 {
    pub root: PathBuf,
    pub sequence: String,
    pub calibration: Calibration,
    pub frames: Vec<Frame>,
}

pub fn frame_file(index: u32, ext: &str) -> String {
    format!("{index:010}.{ext}")
}

impl Kitti360 {
    /// Opens `root` for `sequence`, keeping the posed frames in `range` (all when `None`).
    pub fn open(
        root: &Path,
        sequence: &str,
        range: Option<RangeInclusive<u32>>,
    ) -> DataResult<Kitti360> {
        let calibration = Calibration::read(root)?;
        let poses_dir = root.join("data_poses").join(sequence);
        let poses_path = poses_dir.join("poses.txt");
        let poses = framed_lines(&poses_path, 12, "an IMU-to-world pose (12 numbers)")?;
        let cam_path = poses_dir.join("cam0_to_world.txt");
        let cam_poses = if cam_path.is_file() {
            framed_lines(&cam_path, 16, "a cam0-to-world pose (16 numbers)")?
        } else {
            BTreeMap::new()
        };
        let image_ts = Self::optional_timestamps(
            &root
                .join("data_2d_raw")
                .join(sequence)
                .join("image_00")
                .join("timestamps.txt"),
        )?;
        let scan_ts = Self::optional_timestamps(
            &root
                .join("data_3d_raw")
                .join(sequence)
                .join("velodyne_points")
                .join("timestamps.txt"),
        )?;
        let mut frames = Vec::new();
        for (&index, (line, v)) in &poses {
            if range.as_ref().is_some_and(|r| !r.contains(&index)) {
                continue;
            }
            check_rotation(&poses_path, *line, &rotation_of_3x4(v))?;
            let imu_to_world = se3_from_3x4(v);
            let cam_to_world = match cam_poses.get(&index) {
                Some((line, m)) => {
                    check_rotation(&cam_path, *line, &rotation_of_3x4(m))?;
                    CameraToWorld(se3_from_4x4(m))
                }
                None => cam0_to_world(
                    &imu_to_world,
                    &calibration.cam_to_pose,
                    &calibration.r_rect_00,
                ),
            };
            frames.push(Frame {
                index,
                imu_to_world,
                cam_to_world,
                image_timestamp: image_ts.get(index as usize).copied(),
                scan_timestamp: scan_ts.get(index as usize).copied(),
            });
        }
        Ok(Kitti360 {
            root: root.to_path_buf(),
            sequence: sequence.to_string(),
            calibration,
            frames,
        })
    }

    fn optional_timestamps(path: &Path) -> DataResult<Vec<f64>> {
        if path.is_file() {
            read_timestamps(path)
        } else {
            Ok(Vec::new())
        }
    }

    pub fn camera(&self) -> PinholeCamera {
        self.calibration.camera()
    }

    pub fn frame(&self, index: u32) -> Option<&Frame> {
        self.frames.iter().find(|f| f.index == index)
    }

    pub fn image_path(&self, index: u32) -> PathBuf {
        self.root
            .join("data_2d_raw")
            .join(&self.sequence)
            .join("image_00")
            .join("data_rect")
            .join(frame_file(index, "png"))
    }

    pub fn scan_path(&self, index: u32) -> PathBuf {
        self.root
            .join("data_3d_raw")
            .join(&self.sequence)
            .join("velodyne_points")
            .join("data")
            .join(frame_file(index, "bin"))
    }

    pub fn semantic_path(&self, index: u32) -> PathBuf {
        self.root
            .join("data_2d_semantics")
            .join("train")
            .join(&self.sequence)
            .join("image_00")
            .join("semantic")
            .join(frame_file(index, "png"))
    }

    /// The rectified image of camera 0, checked against S_rect_00.
    pub fn load_image(&self, index: u32) -> DataResult<RgbImage> {
        read_rgb(&self.image_path(index), Some(self.calibration.image_size))
    }

    /// The semantic label ids, or `None` where the frame has no label image.
    pub fn load_semantic(&self, index: u32) -> DataResult<Option<GrayImage>> {
        let path = self.semantic_path(index);
        if !path.is_file() {
            return Ok(None);
        }
        read_gray(&path, Some(self.calibration.image_size)).map(Some)
    }

    /// The LiDAR scan: points `[x, y, z, reflectance]` in the LiDAR frame.
    pub fn load_scan(&self, index: u32) -> DataResult<Vec<[f32; 4]>> {
        read_velodyne(&self.scan_path(index))
    }
}

/// Reads a velodyne `.bin`: little-endian f32 quadruples.
pub fn read_velodyne(path: &Path) -> DataResult<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    if bytes.len() % 16 != 0 {
        return Err(DataError::format(
            path,
            format!(
                "{} bytes is not a whole number of 16-byte points (x, y, z, reflectance as f32)",
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f =
                |i: usize| f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]]);
            [f(0), f(1), f(2), f(3)]
        })
        .collect())
}

pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> DataResult<()> {
    let mut bytes = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_round_trip() {
        let s = "2013-05-28 08:46:02.885700346";
        let t = parse_timestamp(s).unwrap();
        assert!((t - 1_369_730_762.885_700_3).abs() < 1e-5, "{t}");
        assert_eq!(format_timestamp(t)[..26], s[..26]);
        assert!(parse_timestamp("2013-13-28 08:46:02.1").is_none());
        assert!(parse_timestamp("yesterday").is_none());
    }
}
