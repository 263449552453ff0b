//! The colourised point cloud a map starts from: LiDAR scans (or RGB-D depth) accumulated in
//! the world frame and voxel-downsampled; each point coloured from the nearest image that sees
//! it, with a depth test against that frame's own scan so that occluded points are not
//! painted; points whose pixel is sky or a movable class are dropped.

use std::collections::HashMap;

use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::Vector3;

use crate::data::image::{GrayImage, RgbImage};
use crate::data::kitti360::{labels, Kitti360};
use crate::data::rgbd::RgbdDataset;
use crate::data::DataResult;
use crate::geom::{CameraToWorld, PinholeCamera};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColouredPoint {
    pub position: [f32; 3],
    pub colour: [f32; 3],
}

impl ColouredPoint {
    /// The point `p` with the colour of pixel (x, y) of `image`.
    fn at(p: &Vector3<f64>, image: &RgbImage, x: u32, y: u32) -> ColouredPoint {
        let k = 3 * (y * image.width + x) as usize;
        ColouredPoint {
            position: [p.x as f32, p.y as f32, p.z as f32],
            colour: [0, 1, 2].map(|c| image.data[k + c] as f32 / 255.0),
        }
    }
}

#[derive(Debug, Clone)]
pub struct CloudConfig {
    /// Voxel edge of the downsampling, metres.
    pub voxel: f64,
    /// Use every n-th scan (consecutive scans overlap almost entirely).
    pub scan_stride: usize,
    /// Ignore returns nearer or farther than this (metres).
    pub min_range: f64,
    pub max_range: f64,
    /// Candidate images per point, nearest camera first.
    pub colour_candidates: usize,
    /// A point is occluded in an image when it lies this much (relative) behind the depth
    /// the frame's own scan saw at that pixel.
    pub occlusion_tolerance: f64,
    /// Complete facades, trees and poles above what the range sensor saw (see `complete_upright`);
    /// the voxel edge of those points, metres (0 turns it off).
    pub facade_voxel: f64,
    /// Complete facades from every n-th colour frame.
    pub facade_stride: usize,
}

impl Default for CloudConfig {
    fn default() -> Self {
        CloudConfig {
            voxel: 0.05,
            scan_stride: 2,
            min_range: 2.0,
            max_range: 45.0,
            colour_candidates: 24,
            occlusion_tolerance: 0.08,
            facade_voxel: 0.2,
            facade_stride: 4,
        }
    }
}

/// One image the cloud is coloured from.
pub struct ColourSource {
    pub pose: CameraToWorld,
    pub image: RgbImage,
    /// Semantic labels (KITTI-360 ids), when the dataset has them.
    pub labels: Option<GrayImage>,
    /// Depth along the optical axis seen by this frame's own range sensor, at 1/`ZBUF` size;
    /// infinite where it saw nothing.
    zbuf: Vec<f32>,
}

const ZBUF: u32 = 4;

fn zbuffer(cam: &PinholeCamera, points_cam: impl Iterator<Item = Vector3<f64>>) -> Vec<f32> {
    let (w, h) = (cam.width.div_ceil(ZBUF), cam.height.div_ceil(ZBUF));
    let mut z = vec![f32::INFINITY; (w * h) as usize];
    for p in points_cam {
        if let Some(uv) = cam.project(&p) {
            if cam.contains(&uv) {
                let k = ((uv.y as u32 / ZBUF) * w + uv.x as u32 / ZBUF) as usize;
                z[k] = z[k].min(p.z as f32);
            }
        }
    }
    // One cell of dilation: LiDAR rings leave gaps between them.
    let src = z.clone();
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let mut m = src[(y * w as i64 + x) as usize];
            for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x + dx, y + dy);
                if nx >= 0 && ny >= 0 && nx < w as i64 && ny < h as i64 {
                    m = m.min(src[(ny * w as i64 + nx) as usize]);
                }
            }
            z[(y * w as i64 + x) as usize] = m;
        }
    }
    z
}

/// Accumulates world points into voxels (mean position per voxel).
#[derive(Default)]
pub struct VoxelAccumulator {
    cells: HashMap<(i64, i64, i64), ([f64; 3], u32)>,
}

impl VoxelAccumulator {
    pub fn add(&mut self, p: &Vector3<f64>, voxel: f64) {
        let key = voxel_key(p, voxel);
        let e = self.cells.entry(key).or_insert(([0.0; 3], 0));
        e.0[0] += p.x;
        e.0[1] += p.y;
        e.0[2] += p.z;
        e.1 += 1;
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Voxel means in key order (deterministic).
    pub fn points(&self) -> Vec<Vector3<f64>> {
        let mut keys: Vec<_> = self.cells.keys().copied().collect();
        keys.sort_unstable();
        keys.iter()
            .map(|k| {
                let (s, n) = self.cells[k];
                Vector3::new(s[0] / n as f64, s[1] / n as f64, s[2] / n as f64)
            })
            .collect()
    }
}

/// Colours `points` from `sources`; drops the ones no image sees, and the sky and movable.
pub fn colourise(
    points: &[Vector3<f64>],
    cam: &PinholeCamera,
    sources: &[ColourSource],
    cfg: &CloudConfig,
) -> Vec<ColouredPoint> {
    let mut centres: KdTree<f64, 3> = KdTree::with_capacity(sources.len().max(1));
    for (i, s) in sources.iter().enumerate() {
        let c = s.pose.centre();
        centres.add(&[c.x, c.y, c.z], i as u64);
    }
    let zw = cam.width.div_ceil(ZBUF);
    let mut out = Vec::with_capacity(points.len());
    for p in points {
        for n in centres.nearest_n::<SquaredEuclidean>(&[p.x, p.y, p.z], cfg.colour_candidates) {
            let s = &sources[n.item as usize];
            let pc = s.pose.inverse().world_to_camera_point(p);
            let Some(uv) = cam.project(&pc) else { continue };
            if pc.z < 0.5 || !cam.contains(&uv) {
                continue;
            }
            let (x, y) = (uv.x as u32, uv.y as u32);
            let seen = s.zbuf[((y / ZBUF) * zw + x / ZBUF) as usize] as f64;
            if pc.z > seen * (1.0 + cfg.occlusion_tolerance) + 0.05 {
                continue; // something nearer stands in front of it in this view
            }
            if let Some(l) = &s.labels {
                let id = l.get(x, y);
                if id == labels::SKY || labels::is_movable(id) {
                    break; // the point lies on something that moves (or is a sky artefact)
                }
            }
            out.push(ColouredPoint::at(p, &s.image, x, y));
            break;
        }
    }
    out
}

/// A frame's points in its camera frame, each with its range as the sensor measures it.
type FramePoints = (CameraToWorld, Vec<(Vector3<f64>, f64)>);

/// Reads every frame once: the scan frames (every `scan_stride`-th of `scan_frames`) feed
/// the voxels, the colour frames give images and the depth buffers of the occlusion test.
fn build_cloud(
    cam: &PinholeCamera,
    scan_frames: &[u32],
    colour_frames: &[u32],
    cfg: &CloudConfig,
    progress: &dyn Fn(&str, u64, u64),
    points_of: &dyn Fn(u32) -> DataResult<Option<FramePoints>>,
    image_of: &dyn Fn(u32) -> DataResult<(RgbImage, Option<GrayImage>)>,
) -> DataResult<Vec<ColouredPoint>> {
    let scans: std::collections::BTreeSet<u32> = scan_frames
        .iter()
        .copied()
        .step_by(cfg.scan_stride.max(1))
        .collect();
    let colours: std::collections::BTreeSet<u32> = colour_frames.iter().copied().collect();
    let all: Vec<u32> = scans.union(&colours).copied().collect();
    let mut acc = VoxelAccumulator::default();
    let mut sources = Vec::new();
    for (i, &f) in all.iter().enumerate() {
        let Some((pose, points)) = points_of(f)? else {
            continue;
        };
        if scans.contains(&f) {
            for (p, range) in &points {
                if *range >= cfg.min_range && *range <= cfg.max_range {
                    acc.add(&pose.camera_to_world_point(p), cfg.voxel);
                }
            }
        }
        if colours.contains(&f) {
            let zbuf = zbuffer(cam, points.iter().map(|(p, _)| *p));
            let (image, labels) = image_of(f)?;
            sources.push(ColourSource {
                pose,
                image,
                labels,
                zbuf,
            });
        }
        progress("reading frames", i as u64 + 1, all.len() as u64);
    }
    let points = acc.points();
    progress("colouring points", 0, points.len() as u64);
    let mut cloud = colourise(&points, cam, &sources, cfg);
    if cfg.facade_voxel > 0.0 {
        progress("completing facades", 0, sources.len() as u64);
        let extra = complete_upright(cam, &sources, &cloud, cfg);
        cloud.extend(extra);
    }
    Ok(cloud)
}

fn voxel_key(p: &Vector3<f64>, voxel: f64) -> (i64, i64, i64) {
    (
        (p.x / voxel).floor() as i64,
        (p.y / voxel).floor() as i64,
        (p.z / voxel).floor() as i64,
    )
}

/// Classes whose upper parts the range sensor misses and that stand upright, so that
/// `complete_upright` can carry them up: facades, trees, poles.
const UPRIGHT: [u8; 3] = [labels::BUILDING, labels::VEGETATION, labels::POLE];

/// Points for the parts of facades, trees and poles the range sensor never sees. A car's
/// LiDAR looks at most a few degrees up, so above the first floor or two a facade (and a
/// tree's crown, a pole's top) has no return, while the camera sees it whole. They stand
/// upright: in an image column, the pixels of the same class above the highest one the
/// sensor saw lie at about the same horizontal distance from the camera (world z is up;
/// exact for walls and poles, a crown's radius off for a tree, which training corrects).
/// Each such pixel becomes a point coloured by the image; a point whose voxel
/// (`facade_voxel`) already holds a sensed point is left out. Frames without semantic
/// labels contribute nothing.
pub fn complete_upright(
    cam: &PinholeCamera,
    sources: &[ColourSource],
    sensed: &[ColouredPoint],
    cfg: &CloudConfig,
) -> Vec<ColouredPoint> {
    let v = cfg.facade_voxel;
    let mut taken: std::collections::HashSet<(i64, i64, i64)> = sensed
        .iter()
        .map(|p| {
            let q = Vector3::new(
                p.position[0] as f64,
                p.position[1] as f64,
                p.position[2] as f64,
            );
            voxel_key(&q, v)
        })
        .collect();
    let (zw, zh) = (cam.width.div_ceil(ZBUF), cam.height.div_ceil(ZBUF));
    let mut out = Vec::new();
    for s in sources.iter().step_by(cfg.facade_stride.max(1)) {
        let Some(lab) = &s.labels else { continue };
        let centre = s.pose.centre();
        let pixel = |cx: u32, cy: u32| (cx * ZBUF + ZBUF / 2, cy * ZBUF + ZBUF / 2);
        let class = |cx: u32, cy: u32| {
            let (x, y) = pixel(cx, cy);
            (x < cam.width && y < cam.height).then(|| lab.get(x, y))
        };
        for cx in 0..zw {
            // The highest cell of this column where the sensor saw an upright class.
            let Some(support) = (0..zh).find(|&cy| {
                s.zbuf[(cy * zw + cx) as usize].is_finite()
                    && class(cx, cy).is_some_and(|c| UPRIGHT.contains(&c))
            }) else {
                continue;
            };
            let kind = class(cx, support);
            let (sx, sy) = pixel(cx, support);
            let z = s.zbuf[(support * zw + cx) as usize] as f64;
            let ps = s
                .pose
                .camera_to_world_point(&cam.unproject(&PinholeCamera::pixel_centre(sx, sy), z));
            let horizontal = ((ps.x - centre.x).powi(2) + (ps.y - centre.y).powi(2)).sqrt();
            if horizontal > cfg.max_range {
                continue;
            }
            // Upwards from the support while the pixels stay on its class.
            for cy in (0..support).rev() {
                if class(cx, cy) != kind {
                    break;
                }
                let (x, y) = pixel(cx, cy);
                let ray = s
                    .pose
                    .camera_to_world_point(&cam.unproject(&PinholeCamera::pixel_centre(x, y), 1.0))
                    - centre;
                let rh = (ray.x * ray.x + ray.y * ray.y).sqrt();
                if rh < 1e-6 {
                    break;
                }
                let p = centre + ray * (horizontal / rh);
                if !taken.insert(voxel_key(&p, v)) {
                    continue;
                }
                out.push(ColouredPoint::at(&p, &s.image, x, y));
            }
        }
    }
    out
}

/// The colourised cloud of KITTI-360 frames `colour_frames` (images) from the scans of
/// `scan_frames`.
pub fn kitti360_cloud(
    data: &Kitti360,
    scan_frames: &[u32],
    colour_frames: &[u32],
    cfg: &CloudConfig,
    progress: &dyn Fn(&str, u64, u64),
) -> DataResult<Vec<ColouredPoint>> {
    let velo_to_cam = data.calibration.velo_to_cam();
    let points_of = |f: u32| -> DataResult<Option<FramePoints>> {
        let Some(frame) = data.frame(f) else {
            return Ok(None);
        };
        let points = data
            .load_scan(f)?
            .iter()
            .map(|p| {
                let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                (velo_to_cam.transform_point(&pv), pv.norm())
            })
            .collect();
        Ok(Some((frame.cam_to_world, points)))
    };
    let image_of = |f: u32| Ok((data.load_image(f)?, data.load_semantic(f)?));
    build_cloud(
        &data.camera(),
        scan_frames,
        colour_frames,
        cfg,
        progress,
        &points_of,
        &image_of,
    )
}

/// The same for RGB-D frames: the depth images stand in for the scans (range = depth).
pub fn rgbd_cloud(
    data: &RgbdDataset,
    scan_frames: &[u32],
    colour_frames: &[u32],
    cfg: &CloudConfig,
    progress: &dyn Fn(&str, u64, u64),
) -> DataResult<Vec<ColouredPoint>> {
    let points_of = |f: u32| -> DataResult<Option<FramePoints>> {
        let Some(frame) = data.frames.iter().find(|x| x.index == f) else {
            return Ok(None);
        };
        let points = data
            .depth_points(f, 2)?
            .into_iter()
            .map(|p| (p, p.z))
            .collect();
        Ok(Some((frame.cam_to_world, points)))
    };
    let image_of = |f: u32| Ok((data.load_color(f)?, None));
    build_cloud(
        &data.camera,
        scan_frames,
        colour_frames,
        cfg,
        progress,
        &points_of,
        &image_of,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Se3;
    use nalgebra::Matrix3;

    /// A 64x64 camera at 1.5 m looking along world +x (camera y is world -z): a tree crown
    /// (vegetation) fills the columns 0..32 from row 0 to 40, sky the rest of the upper half;
    /// the range sensor saw only the cells of rows 36..40 (centre row 38), 10 m away.
    #[test]
    fn a_tree_crown_is_carried_up_at_the_distance_the_sensor_saw() {
        let cam = PinholeCamera {
            fx: 32.0,
            fy: 32.0,
            cx: 32.0,
            cy: 32.0,
            width: 64,
            height: 64,
        };
        let r = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let pose = CameraToWorld(Se3::from_rt(r, Vector3::new(0.0, 0.0, 1.5)));
        let mut labels_img = GrayImage::new(64, 64);
        for y in 0..64u32 {
            for x in 0..64u32 {
                labels_img.data[(y * 64 + x) as usize] = if y <= 40 && x < 32 {
                    labels::VEGETATION
                } else if y <= 40 {
                    labels::SKY
                } else {
                    labels::ROAD
                };
            }
        }
        let (zw, zh) = (64 / ZBUF, 64 / ZBUF);
        let mut zbuf = vec![f32::INFINITY; (zw * zh) as usize];
        for cx in 0..zw {
            zbuf[((36 / ZBUF) * zw + cx) as usize] = 10.0;
        }
        let source = ColourSource {
            pose,
            image: RgbImage::new(64, 64),
            labels: Some(labels_img),
            zbuf,
        };
        let cfg = CloudConfig {
            facade_voxel: 0.05,
            facade_stride: 1,
            ..CloudConfig::default()
        };
        let points = complete_upright(&cam, &[source], &[], &cfg);
        // Columns 0..32 of the crown, the 9 cells above the support each; none on the sky.
        assert_eq!(points.len(), (32 / ZBUF * 9) as usize, "{}", points.len());
        // A column's rays lie in one vertical plane, so its points stay on the vertical
        // through the support point: 10 m ahead.
        for p in &points {
            assert!((p.position[0] - 10.0).abs() < 1e-3, "{p:?}");
            assert!(
                p.position[1] > 0.0,
                "a crown point right of the axis: {p:?}"
            );
            // Above the support point (row 38.5: 1.5 - 6.5 / 32 * 10 m).
            assert!(p.position[2] > 1.5 - 6.5 / 32.0 * 10.0 + 0.1, "{p:?}");
        }
    }
}
