//! The relocalizer: from one image and a coarse prior (metres and tens of degrees off) to a
//! pose, as the paper does it. The submap around the prior is loaded into the GPU renderer;
//! candidate poses on a grid around the prior are rendered in batches at reduced size and
//! scored by NCC on the GPU (on images with their local contrast taken out, each at the
//! sideways shifts that stand for turns within its yaw cell); the best distinct candidates
//! are refined by features and PnP against the render. Every outcome is a report: a
//! failure says why and never carries a success status.

use std::sync::Arc;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::Serialize;

use super::align::{align, leave_out_low, AlignConfig, Reference};
use super::ncc::ShiftedNcc;
use super::refine::{depth_at, pnp_joint, pnp_step, position_spread, Evidence, RefineConfig};
pub use super::search::{stand_in, yaw_shift_px, SearchArea, SearchConfig};
pub use super::RefineLevel;
use crate::data::image::{GrayImage, RgbImage};
use crate::features::matching::GpuMatcher;
use crate::features::{FeatureExtractor, Features};
use crate::geom::kitti360::{perturb, yaw};
use crate::geom::pose::pose_delta;
use crate::geom::{CameraToWorld, PinholeCamera, Se3, WorldToCamera};
use crate::gpu::{Arena, ArenaCapacities, Gpu};
use crate::map::submap;
use crate::map::TileSet;
use crate::splat::gpu::{GpuSplatter, SplatCapacities};
use crate::splat::Gaussian;
use nalgebra::{Matrix6, Vector3};

#[derive(Debug, Clone)]
pub struct RelocConfig {
    pub search: SearchConfig,
    pub refine: RefineConfig,
    /// The photometric alignment after PnP.
    pub align: AlignConfig,
    /// Submap radius around the prior, metres.
    pub submap_radius: f64,
    pub max_gaussians: usize,
    /// Refinement renders at 1/`refine_downsample` of the image size.
    pub refine_downsample: u32,
    /// The map's background (its sky): renders are composited on it.
    pub background: [f32; 3],
    /// A second GPU half for the Gaussians, where a tracker stages the next submap.
    pub double_buffered: bool,
}

impl Default for RelocConfig {
    fn default() -> Self {
        RelocConfig {
            search: SearchConfig::default(),
            refine: RefineConfig::default(),
            align: AlignConfig::default(),
            submap_radius: 150.0,
            max_gaussians: 1_500_000,
            refine_downsample: 2,
            background: [0.0; 3],
            double_buffered: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Success,
    Failed,
}

/// The JSON report of one localization.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub status: Status,
    /// Why it failed (empty on success).
    pub reason: String,
    /// Camera-to-world as a row-major 4x4, when a pose was found.
    pub pose: Option<[[f64; 4]; 4]>,
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
    pub candidates_scored: usize,
    /// Candidates refined (the search's best distinct ones, in turn until one succeeds).
    pub candidates_refined: usize,
    /// Renders in all: one per candidate scored, one per refinement step and alignment.
    pub renders: usize,
    pub best_ncc: f32,
    pub matches: usize,
    pub inliers: usize,
    pub iterations: u32,
    /// The 1-sigma spread (metres) of the refined position along the camera's x, y and z
    /// from the PnP evidence (`refine::position_spread`), when it pins all three.
    pub position_spread_m: Option<[f64; 3]>,
    /// The refined pose's covariance from that evidence (`refine::pose_covariance`: a right
    /// perturbation in the camera's frame, translation first).
    #[serde(skip)]
    pub pose_covariance: Option<Matrix6<f64>>,
    /// Pixels the photometric alignment used (0: it did not run or was not trusted).
    pub align_pixels: usize,
    pub gaussians: usize,
    /// Seconds per stage: submap, search, refine (the photometric alignment's share of it
    /// also on its own), total.
    pub seconds: StageTimes,
}

impl Report {
    /// The refined pose's covariance, and the position spread it implies.
    pub(super) fn set_covariance(&mut self, cov: Option<Matrix6<f64>>) {
        self.pose_covariance = cov;
        self.position_spread_m = cov.map(|c| position_spread(&c).into());
    }

    /// The pose found, as a camera-to-world transform.
    pub fn camera_to_world(&self) -> Option<CameraToWorld> {
        self.pose.map(|m| {
            CameraToWorld(crate::geom::Se3::from_matrix(&nalgebra::Matrix4::from_fn(
                |i, j| m[i][j],
            )))
        })
    }

    pub(super) fn failed() -> Report {
        Report {
            status: Status::Failed,
            reason: String::new(),
            pose: None,
            x: f64::NAN,
            y: f64::NAN,
            yaw_deg: f64::NAN,
            candidates_scored: 0,
            candidates_refined: 0,
            renders: 0,
            best_ncc: f32::NAN,
            matches: 0,
            inliers: 0,
            iterations: 0,
            position_spread_m: None,
            pose_covariance: None,
            align_pixels: 0,
            gaussians: 0,
            seconds: StageTimes::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StageTimes {
    pub submap: f64,
    pub search: f64,
    pub refine: f64,
    pub align: f64,
    pub total: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum RelocError {
    #[error("the query image is {got_w}x{got_h}; the map's camera expects {want_w}x{want_h}")]
    WrongSize {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("the prior ({x:.1}, {y:.1}) lies outside every tile of the map (no voxel within {radius} m)")]
    OutsideMap { x: f64, y: f64, radius: f64 },
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    #[error(transparent)]
    Map(#[from] crate::map::TileSetError),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error("the keyframe worker: {0}")]
    KeyframeWorker(String),
}

/// The query at the refinement's size: its features and its luma.
struct QueryAtLevel {
    features: Features,
    luma: Vec<f32>,
}

/// The luma of `img` at 1/`f` size by box filtering, as 8 bits (its camera:
/// [`PinholeCamera::box_filtered`]).
pub(super) fn box_gray(img: &RgbImage, f: u32) -> GrayImage {
    let (w, h) = (img.width / f, img.height / f);
    let full = img.to_gray_f32();
    let mut out = GrayImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for dy in 0..f {
                for dx in 0..f {
                    s += full[((y * f + dy) * img.width + x * f + dx) as usize];
                }
            }
            out.data[(y * w + x) as usize] = (s / (f * f) as f32 * 255.0 + 0.5) as u8;
        }
    }
    out
}

/// With `GSRELOC_DEBUG_DIR` set, the images the relocalizer compares are written there.
fn debug_dump(name: &str, img: &GrayImage) {
    if let Some(dir) = std::env::var_os("GSRELOC_DEBUG_DIR") {
        let path = std::path::Path::new(&dir).join(name);
        if let Err(e) = crate::data::image::write_gray_png(&path, img) {
            tracing::warn!("debug image not written: {e}");
        }
    }
}

pub(super) fn to_f32(g: &GrayImage) -> Vec<f32> {
    g.data.iter().map(|&v| v as f32 / 255.0).collect()
}

/// The per-pixel depth the alignment trusts in a render at `pose` through `cam`: 0 at low
/// alpha, at depth edges and (with `max_drop_m`) on the road.
pub(super) fn align_depth(
    cfg: &RelocConfig,
    cam: &PinholeCamera,
    pose: &CameraToWorld,
    depth: &[f32],
    alpha: &[f32],
) -> Vec<f32> {
    let (w, h) = (cam.width, cam.height);
    let mut out: Vec<f32> = (0..w * h)
        .map(|k| {
            let (x, y) = ((k % w) as f32 + 0.5, (k / w) as f32 + 0.5);
            depth_at(depth, alpha, w, h, x, y, &cfg.refine).unwrap_or(0.0)
        })
        .collect();
    leave_out_low(&mut out, cam, &pose.0.rotation(), cfg.align.max_drop_m);
    out
}

/// Candidate poses on the grid around `prior`: offsets in x, y and yaw (the full turn).
pub fn grid(
    prior: &CameraToWorld,
    range: f64,
    step_xy: f64,
    step_yaw_deg: f64,
) -> Vec<CameraToWorld> {
    grid_within(prior, range, step_xy, step_yaw_deg, 180.0)
}

/// The same with yaw offsets only within ±`yaw_range_deg`.
pub fn grid_within(
    prior: &CameraToWorld,
    range: f64,
    step_xy: f64,
    step_yaw_deg: f64,
    yaw_range_deg: f64,
) -> Vec<CameraToWorld> {
    let n = (range / step_xy).floor() as i64;
    let yaw_offsets: Vec<i64> = if yaw_range_deg >= 180.0 {
        (0..(360.0 / step_yaw_deg).round().max(1.0) as i64).collect()
    } else {
        let m = (yaw_range_deg / step_yaw_deg).floor() as i64;
        (-m..=m).collect()
    };
    let mut out = Vec::new();
    for iy in -n..=n {
        for ix in -n..=n {
            for &k in &yaw_offsets {
                out.push(perturb(
                    prior,
                    ix as f64 * step_xy,
                    iy as f64 * step_xy,
                    (k as f64 * step_yaw_deg).to_radians(),
                ));
            }
        }
    }
    out
}

/// `pose` turned about the world's up axis by the yaw a sideways shift of `shift` pixels
/// (at focal length `fx`) stands for: a turn of `a` to the left moves the view `fx tan a`
/// to the right. A camera far from level (its image y more than 25 degrees off the world's
/// down) is left as it is: a turn about the world's up axis does not move its view
/// sideways.
fn turned_by_shift(pose: &CameraToWorld, shift: i32, fx: f64) -> CameraToWorld {
    let up_in_camera = pose.0.rotation().transpose() * nalgebra::Vector3::z();
    if shift == 0 || -up_in_camera.y < 0.9 {
        return *pose;
    }
    perturb(
        pose,
        0.0,
        0.0,
        (shift as f64 / (fx * -up_in_camera.y)).atan(),
    )
}

/// The best `keep` distinct coarse cells of `ranked` (best first) whose own cell no place in
/// `searched` covers. A cell beside a better one is left out of that round (the same
/// hypothesis, most likely) but not out of the next: the fine grid around a place reaches
/// only half a coarse step, and the truth's own cell can lie beside a look-alike's.
fn next_places(
    ranked: &[(CameraToWorld, f32)],
    searched: &[CameraToWorld],
    keep: usize,
    coarse_xy: f64,
    coarse_yaw_deg: f64,
) -> Vec<(CameraToWorld, f32)> {
    let fresh: Vec<_> = ranked
        .iter()
        .copied()
        .filter(|(p, _)| {
            !searched.iter().any(|c| {
                let (dt, dr) = pose_delta(c, p);
                dt <= coarse_xy / 2.0 + 1e-6 && dr <= coarse_yaw_deg / 2.0 + 1e-6
            })
        })
        .collect();
    distinct_best(&fresh, keep, coarse_xy, coarse_yaw_deg)
}

/// Within 1.5 grid steps in position and yaw: one hypothesis, not two.
fn same_place(a: &CameraToWorld, b: &CameraToWorld, step_xy: f64, step_yaw_deg: f64) -> bool {
    let (dt, dr) = pose_delta(a, b);
    dt <= 1.5 * step_xy && dr <= 1.5 * step_yaw_deg
}

/// The best `k` of `ranked` (sorted best first) that are distinct hypotheses: a candidate
/// within 1.5 steps in both position and yaw of one already taken is the same place seen
/// again, and refining it would end where that one did. Keeping only the top few of a
/// ranking let one look-alike (a street seen from its other end scores as well as the
/// truth at 1/8 size) take every slot.
fn distinct_best(
    ranked: &[(CameraToWorld, f32)],
    k: usize,
    step_xy: f64,
    step_yaw_deg: f64,
) -> Vec<(CameraToWorld, f32)> {
    let mut taken: Vec<(CameraToWorld, f32)> = Vec::with_capacity(k);
    for &(pose, score) in ranked {
        if taken.len() == k {
            break;
        }
        if !taken
            .iter()
            .any(|(t, _)| same_place(t, &pose, step_xy, step_yaw_deg))
        {
            taken.push((pose, score));
        }
    }
    taken
}

pub struct Relocalizer {
    pub(super) cam: PinholeCamera,
    pub(super) cfg: RelocConfig,
    /// The refinement's, the alignment's and the keyframes' renders: one view at a time.
    pub(super) splat: GpuSplatter,
    /// The search's batches of reduced-size renders, of the submap's stand-in
    /// ([`stand_in`]), made for each search.
    search_splat: GpuSplatter,
    /// Where the next stand-in is to be made for, and the search's range: made at the
    /// search's first score, so that a refinement that needs no search makes none.
    stand_in_for: Option<(Vector3<f64>, f64)>,
    ncc: ShiftedNcc,
    /// The coarse grid's scoring, at the shifts of its wider yaw step (coarse-to-fine only).
    ncc_coarse: Option<ShiftedNcc>,
    pub(super) matcher: GpuMatcher,
    /// LighterGlue in place of the mutual nearest neighbours in the refinement, where the
    /// matcher comparison asks for it (`eval single --matcher lighterglue`).
    #[cfg(feature = "onnx")]
    glue: Option<crate::features::lighterglue::LighterGlue>,
    /// The refinement's match threshold in place of the features' own (a sweep's).
    min_similarity: Option<f32>,
    pub(super) features: Box<dyn FeatureExtractor>,
    /// The inliers of every step of the refinement under way.
    pub(super) evidence: Evidence,
    /// The submap rendered, kept for a keyframe worker to render from too, and how many
    /// times it has changed.
    submap: Arc<Vec<Gaussian>>,
    submap_version: u64,
    /// Views rendered since this relocalizer was made: a report's cost in renders.
    pub(super) renders: usize,
    _arena: Arena,
}

impl Relocalizer {
    pub fn new(
        gpu: &Gpu,
        cam: PinholeCamera,
        cfg: RelocConfig,
        features: Box<dyn FeatureExtractor>,
    ) -> Result<Relocalizer, RelocError> {
        let caps = SplatCapacities::single_view(cfg.max_gaussians, cam.width, cam.height);
        let small = cam.box_filtered(cfg.search.downsample);
        let batch = cfg.search.batch.max(1);
        // A stand-in is never larger than its submap.
        let search_caps = SplatCapacities {
            max_views: batch,
            ..SplatCapacities::single_view(cfg.max_gaussians, small.width, small.height)
        };
        let shifts = [false, true].map(|coarse| yaw_shift_px(&cfg.search, &small, coarse));
        let coarse_bytes = match cfg.search.coarse_to_fine {
            true => ShiftedNcc::bytes(small.width, small.height, shifts[1], batch),
            false => 0,
        };
        let ncc_bytes =
            ShiftedNcc::bytes(small.width, small.height, shifts[0], batch) + coarse_bytes;
        let (md, mh) = GpuMatcher::bytes(4096, 256);
        let spare_half = if cfg.double_buffered {
            caps.max_gaussians as u64 * crate::splat::gaussian::GAUSSIAN_BYTES
        } else {
            0
        };
        let base = caps.arena(ncc_bytes + md + spare_half);
        let search_base = search_caps.arena(0);
        let arena = Arena::new(
            gpu,
            ArenaCapacities {
                device_local: base.device_local + search_base.device_local,
                host_visible: base.host_visible + search_base.host_visible + 2 * ncc_bytes + mh,
            },
        )?;
        let splat = if cfg.double_buffered {
            GpuSplatter::double_buffered(gpu, &arena, caps)?
        } else {
            GpuSplatter::new(gpu, &arena, caps)?
        };
        let search_splat = GpuSplatter::new(gpu, &arena, search_caps)?;
        let ncc = ShiftedNcc::new(gpu, &arena, small.width, small.height, shifts[0], batch)?;
        let ncc_coarse = match cfg.search.coarse_to_fine {
            true => Some(ShiftedNcc::new(
                gpu,
                &arena,
                small.width,
                small.height,
                shifts[1],
                batch,
            )?),
            false => None,
        };
        let matcher = GpuMatcher::new(gpu, &arena, 4096, 256)?;
        Ok(Relocalizer {
            cam,
            cfg,
            splat,
            search_splat,
            stand_in_for: None,
            ncc,
            ncc_coarse,
            matcher,
            #[cfg(feature = "onnx")]
            glue: None,
            min_similarity: None,
            features,
            evidence: Evidence::default(),
            submap: Arc::new(Vec::new()),
            submap_version: 0,
            renders: 0,
            _arena: arena,
        })
    }

    /// Matches the refinement's renders with LighterGlue from now on.
    #[cfg(feature = "onnx")]
    pub fn use_lighterglue(&mut self, glue: crate::features::lighterglue::LighterGlue) {
        self.glue = Some(glue);
    }

    /// Mutual-nearest-neighbour matches in the refinement must reach `s` from now on.
    pub fn set_min_similarity(&mut self, s: f32) {
        self.min_similarity = Some(s);
    }

    /// The refinement's matches between the query and a render, both of `cam`'s size (which
    /// only LighterGlue needs).
    #[cfg_attr(not(feature = "onnx"), allow(unused_variables))]
    fn refine_matches(
        &mut self,
        query: &Features,
        render: &Features,
        cam: &PinholeCamera,
    ) -> Result<Vec<crate::features::matching::Match>, RelocError> {
        #[cfg(feature = "onnx")]
        if let Some(glue) = self.glue.as_mut() {
            let size = (cam.width, cam.height);
            return glue.match_pairs(query, size, render, size).map_err(|e| {
                crate::features::FeatureError::Backend("LighterGlue".into(), e.to_string()).into()
            });
        }
        let min = self
            .min_similarity
            .unwrap_or_else(|| self.features.min_similarity());
        Ok(self.matcher.match_mutual(query, render, min)?)
    }

    /// Loads the voxels around `(x, y)`; an empty neighbourhood is an error.
    pub fn load_submap(&mut self, set: &TileSet, x: f64, y: f64) -> Result<usize, RelocError> {
        let s = submap::select(set, x, y, self.cfg.submap_radius, self.cfg.max_gaussians)?;
        if s.gaussians.is_empty() {
            return Err(RelocError::OutsideMap {
                x,
                y,
                radius: self.cfg.submap_radius,
            });
        }
        self.splat.upload_gaussians(&s.gaussians)?;
        self.set_submap(Arc::new(s.gaussians));
        Ok(self.submap.len())
    }

    fn set_submap(&mut self, gaussians: Arc<Vec<Gaussian>>) {
        self.submap = gaussians;
        self.submap_version += 1;
    }

    /// The submap rendered, and its version (one more at every change).
    pub fn submap(&self) -> (&Arc<Vec<Gaussian>>, u64) {
        (&self.submap, self.submap_version)
    }

    /// NCC of each of `poses` against `query` (the submap around the first pose): the
    /// search's scoring, for profiles and diagnostics.
    pub fn ncc_profile(
        &mut self,
        set: &TileSet,
        query: &RgbImage,
        poses: &[CameraToWorld],
    ) -> Result<Vec<f32>, RelocError> {
        let Some(first) = poses.first() else {
            return Ok(Vec::new());
        };
        let c = first.centre();
        self.load_submap(set, c.x, c.y)?;
        self.stand_in_for = Some((c, self.cfg.search.range_xy));
        let small = to_f32(&box_gray(query, self.cfg.search.downsample));
        Ok(self
            .score(&small, poses, false)?
            .into_iter()
            .map(|c| c.1)
            .collect())
    }

    /// The search's stand-in for the submap loaded, made where `stand_in_for` asks (once
    /// after each ask), into the search's renderer.
    fn ready_stand_in(&mut self) -> Result<(), RelocError> {
        let Some((centre, range_xy)) = self.stand_in_for.take() else {
            return Ok(());
        };
        let small = self.cam.box_filtered(self.cfg.search.downsample);
        let gaussians = stand_in(&self.submap, range_xy, &small, [centre.x, centre.y]);
        self.search_splat.upload_gaussians(&gaussians)?;
        Ok(())
    }

    /// The render at `pose` as the search sees it (reduced size, on the map's sky, of the
    /// stand-in made for the last search), and the query reduced the same way.
    pub fn search_view(
        &mut self,
        pose: &CameraToWorld,
        query: &RgbImage,
    ) -> Result<(GrayImage, GrayImage), RelocError> {
        self.ready_stand_in()?;
        let small = self.cam.box_filtered(self.cfg.search.downsample);
        self.search_splat.render(&small, &[pose.inverse()])?;
        let img = self.search_splat.read_view(0)?;
        Ok((
            img.gray_over(self.cfg.background),
            box_gray(query, self.cfg.search.downsample),
        ))
    }

    /// NCC of each candidate against the small query, in batches: each candidate turned to
    /// the yaw of its best shift, with that score (at the coarse grid's shifts for
    /// `coarse`).
    fn score(
        &mut self,
        query: &[f32],
        candidates: &[CameraToWorld],
        coarse: bool,
    ) -> Result<Vec<(CameraToWorld, f32)>, RelocError> {
        let small = self.cam.box_filtered(self.cfg.search.downsample);
        let (w, h, radius) = (
            small.width as usize,
            small.height as usize,
            self.cfg.search.local_radius as usize,
        );
        let normalised = |image: Vec<f32>| super::ncc::search_image(image, w, h, radius);
        let query = normalised(query.to_vec());
        self.ready_stand_in()?;
        let mut scored = Vec::with_capacity(candidates.len());
        let mut batch = Vec::new();
        let mut best = Vec::new();
        for chunk in candidates.chunks(self.cfg.search.batch.max(1) as usize) {
            let views: Vec<_> = chunk.iter().map(|p| p.inverse()).collect();
            self.renders += chunk.len();
            self.search_splat.render(&small, &views)?;
            batch.clear();
            for v in 0..chunk.len() as u32 {
                batch.extend(normalised(
                    self.search_splat
                        .read_view(v)?
                        .luma_over(self.cfg.background),
                ));
            }
            let ncc = match (coarse, self.ncc_coarse.as_mut()) {
                (true, Some(c)) => c,
                _ => &mut self.ncc,
            };
            ncc.score(&query, &batch, &mut best)?;
            for (pose, &(score, shift)) in chunk.iter().zip(&best) {
                scored.push((turned_by_shift(pose, shift, small.fx), score));
            }
        }
        Ok(scored)
    }

    /// Feature matching and PnP from `start` until the pose stops moving, then the
    /// photometric alignment. The joint solve keeps the steps rendered within
    /// `repeat_beyond` of where the steps ended (the first steps from a candidate metres
    /// away matched renders of another place); where fewer than two were, the refinement
    /// runs once more from where it ended, with fresh evidence.
    fn refine(
        &mut self,
        query: &QueryAtLevel,
        start: CameraToWorld,
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        let level = RefineLevel {
            downsample: self.cfg.refine_downsample,
            iterations: self.cfg.refine.max_iterations,
        };
        let Refined::Pose { pose: first, near } = self.refine_at(query, start, report, level)?
        else {
            return Ok(None);
        };
        if near >= 2 || pose_delta(&start, &first).0 <= self.cfg.refine.repeat_beyond {
            return Ok(Some(first));
        }
        tracing::debug!("refining again from where the first refinement ended");
        let kept = report.clone();
        match self.refine_at(query, first, report, level)? {
            Refined::Pose { pose: again, .. } => Ok(Some(again)),
            Refined::Failed => {
                *report = kept;
                Ok(Some(first))
            }
        }
    }

    /// The refinement at `level` (the query's features and luma at that size).
    fn refine_at(
        &mut self,
        query_at: &QueryAtLevel,
        start: CameraToWorld,
        report: &mut Report,
        level: RefineLevel,
    ) -> Result<Refined, RelocError> {
        let query = &query_at.features;
        report.position_spread_m = None;
        report.pose_covariance = None;
        let cam = self.cam.box_filtered(level.downsample.max(1));
        let mut pose = start;
        self.evidence.clear();
        for it in 1..=level.iterations.max(1) {
            self.splat.render(&cam, &[pose.inverse()])?;
            self.renders += 1;
            let img = self.splat.read_view(0)?;
            let gray = img.gray_over(self.cfg.background);
            debug_dump(&format!("refine_{it}.png"), &gray);
            let rf = self.features.extract(&gray)?;
            let m = self.refine_matches(query, &rf, &cam)?;
            report.matches = m.len();
            report.iterations = it;
            match pnp_step(
                &cam,
                &pose,
                &img.depth,
                &img.alpha,
                query,
                &rf,
                &m,
                &self.cfg.refine,
                &mut self.evidence,
            ) {
                Ok(step) => {
                    report.inliers = step.inliers;
                    report.set_covariance(step.covariance);
                    let (dt, dr) = pose_delta(&pose, &step.pose);
                    let (st, sr) = pose_delta(&start, &step.pose);
                    if st > self.cfg.refine.max_shift || sr > self.cfg.refine.max_turn_deg {
                        report.reason = format!(
                            "refinement diverged: {st:.2} m and {sr:.1} degrees from its candidate"
                        );
                        return Ok(Refined::Failed);
                    }
                    tracing::debug!(
                        "refine {it}: {} matches, {} lifted, {} inliers, update {dt:.4} m {dr:.3} deg",
                        step.matches,
                        step.lifted,
                        step.inliers
                    );
                    pose = step.pose;
                    if dt < self.cfg.refine.stop_translation
                        && dr < self.cfg.refine.stop_rotation_deg
                    {
                        break;
                    }
                }
                Err(e) => {
                    report.reason = e.to_string();
                    return Ok(Refined::Failed);
                }
            }
        }
        let near = self
            .evidence
            .keep_rendered_within(&pose, self.cfg.refine.repeat_beyond);
        if report.iterations > 1 && near > 0 {
            match pnp_joint(&cam, &pose, &self.evidence, &self.cfg.refine) {
                Ok(joint) => {
                    let (dt, dr) = pose_delta(&pose, &joint.pose);
                    tracing::debug!(
                        "joint: {} of {} agree, {dt:.4} m {dr:.3} deg from the last step, spread {:?} m, steps scatter {:?} m",
                        joint.agree,
                        self.evidence.len(),
                        joint.covariance.map(|c| <[f64; 3]>::from(position_spread(&c))),
                        joint.scatter.map(|s| [s.x, s.y, s.z])
                    );
                    pose = joint.pose;
                    report.set_covariance(joint.covariance);
                }
                Err(e) => {
                    report.reason = e.to_string();
                    return Ok(Refined::Failed);
                }
            }
        }
        for _ in 0..self.cfg.align.renders {
            match self.align_at(&cam, &pose, &query_at.luma, report)? {
                Some(aligned) => pose = aligned,
                None => break,
            }
        }
        Ok(Refined::Pose { pose, near })
    }

    /// The photometric alignment of the query (`luma`, at `cam`'s size) to the render at
    /// `pose`: the aligned pose, or `None` (with the reason logged) where it cannot be
    /// trusted and the PnP pose stands.
    fn align_at(
        &mut self,
        cam: &PinholeCamera,
        pose: &CameraToWorld,
        luma: &[f32],
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        let t = Instant::now();
        self.splat.render(cam, &[pose.inverse()])?;
        self.renders += 1;
        let img = self.splat.read_view(0)?;
        let depth = align_depth(&self.cfg, cam, pose, &img.depth, &img.alpha);
        let reference = Reference {
            cam: *cam,
            luma: &img.luma_over(self.cfg.background),
            depth: &depth,
        };
        let aligned = self.align_to(&reference, pose, pose, luma, report);
        report.seconds.align += t.elapsed().as_secs_f64();
        Ok(aligned)
    }

    /// Aligns the query's `luma` to `reference` (a render at `reference_pose`), starting
    /// from the PnP pose `start`: the aligned pose, or `None` where the PnP pose stands.
    pub(super) fn align_to(
        &self,
        reference: &Reference,
        reference_pose: &CameraToWorld,
        start: &CameraToWorld,
        luma: &[f32],
        report: &mut Report,
    ) -> Option<CameraToWorld> {
        // Points in the reference's camera into the query's: reference -> world -> query.
        let motion = start.inverse().0.compose(&reference_pose.0);
        let max_jump = self.cfg.refine.max_depth_jump;
        let found = match align(reference, luma, &motion, max_jump, &self.cfg.align) {
            Ok(a) => a,
            Err(e) => {
                tracing::debug!("photometric alignment skipped: {e}");
                return None;
            }
        };
        let aligned = WorldToCamera(found.motion.compose(&reference_pose.inverse().0)).inverse();
        let (dt, dr) = pose_delta(start, &aligned);
        tracing::debug!(
            "align: {} px, cost {:.5} -> {:.5}, gain {:.3} offset {:.3}, moved {dt:.4} m {dr:.3} deg",
            found.pixels,
            found.cost_before,
            found.cost_after,
            found.gain,
            found.offset
        );
        if dt > self.cfg.align.max_shift || dr > self.cfg.align.max_turn_deg {
            tracing::debug!("photometric alignment moved too far; the PnP pose stands");
            return None;
        }
        report.align_pixels = found.pixels;
        Some(aligned)
    }

    pub fn camera(&self) -> PinholeCamera {
        self.cam
    }

    pub fn config(&self) -> &RelocConfig {
        &self.cfg
    }

    /// Stages a submap selected elsewhere (off the tracking thread) in the GPU half not
    /// rendered, then renders from it; a failed upload leaves the current submap in place.
    /// Needs `double_buffered`.
    pub fn swap_in_submap(&mut self, gaussians: Arc<Vec<Gaussian>>) -> Result<(), RelocError> {
        self.splat.stage_gaussians(&gaussians)?;
        self.splat.swap_halves()?;
        self.set_submap(gaussians);
        Ok(())
    }

    pub(super) fn check_size(&self, query: &RgbImage) -> Result<(), RelocError> {
        if query.width != self.cam.width || query.height != self.cam.height {
            return Err(RelocError::WrongSize {
                got_w: query.width,
                got_h: query.height,
                want_w: self.cam.width,
                want_h: self.cam.height,
            });
        }
        Ok(())
    }

    /// Localizes `query` from `prior` over the configured search area. Bad input is an
    /// error; a search that finds nothing is a report with status failed.
    pub fn localize(
        &mut self,
        set: &TileSet,
        query: &RgbImage,
        prior: &CameraToWorld,
    ) -> Result<Report, RelocError> {
        self.localize_in(set, query, prior, self.cfg.search.area())
    }

    /// [`Relocalizer::localize`] over `area` around the prior.
    pub fn localize_in(
        &mut self,
        set: &TileSet,
        query: &RgbImage,
        prior: &CameraToWorld,
        area: SearchArea,
    ) -> Result<Report, RelocError> {
        let t0 = Instant::now();
        self.check_size(query)?;
        let c = prior.centre();
        let mut report = Report::failed();
        report.gaussians = self.load_submap(set, c.x, c.y)?;
        let search = self.cfg.search.over(area);
        self.stand_in_for = Some((c, search.range_xy));
        report.seconds.submap = t0.elapsed().as_secs_f64();
        let gray = query.to_gray_f32();
        let mean = gray.iter().sum::<f32>() / gray.len().max(1) as f32;
        let var = gray.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / gray.len().max(1) as f32;
        if var < 1e-4 {
            report.reason = format!("the image is blank (intensity spread {:.4})", var.sqrt());
            report.seconds.total = t0.elapsed().as_secs_f64();
            return Ok(report);
        }
        let t1 = Instant::now();
        let small = to_f32(&box_gray(query, self.cfg.search.downsample));
        let query_refine = box_gray(query, self.cfg.refine_downsample);
        debug_dump("query.png", &query_refine);
        let query_at = QueryAtLevel {
            luma: to_f32(&query_refine),
            features: self.features.extract(&query_refine)?,
        };
        let renders_before = self.renders;
        let ranked = if set.manifest.source.is_handheld() {
            self.search_handheld(&search, &small, prior, &query_at, &mut report)?
        } else {
            self.search(&search, &small, prior, &query_at, &mut report)?
        };
        report.renders = self.renders - renders_before;
        report.seconds.search = t1.elapsed().as_secs_f64() - report.seconds.refine;
        if let Some(pose) = ranked {
            report.status = Status::Success;
            report.reason.clear();
            let m = pose.0.to_matrix();
            report.pose = Some(std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])));
            let p = pose.centre();
            report.x = p.x;
            report.y = p.y;
            report.yaw_deg = yaw(&pose).to_degrees();
        } else if report.reason.is_empty() {
            report.reason = "no candidate refined to a pose".into();
        }
        report.seconds.total = t0.elapsed().as_secs_f64();
        Ok(report)
    }

    /// Scores candidates and refines the best until one succeeds.
    fn search(
        &mut self,
        s: &SearchConfig,
        small: &[f32],
        prior: &CameraToWorld,
        query: &QueryAtLevel,
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        if s.coarse_to_fine {
            return self.search_coarse_to_fine(s, small, prior, query, report);
        }
        let mut all = grid_within(
            prior,
            s.range_xy,
            s.step_xy,
            s.step_yaw_deg,
            s.yaw_range_deg,
        );
        let mut rng = rand_pcg::Pcg64::seed_from_u64(s.seed);
        let early = ((all.len() as f64 * s.early_fraction).ceil() as usize).min(all.len());
        all.shuffle(&mut rng);
        let mut scored = self.score(small, &all[..early], false)?;
        note_scores(report, &scored);
        let best = scored.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some(candidate) = best.filter(|b| b.1 >= s.early_ncc) {
            if let Some(pose) = self.refine_in_turn(query, &[candidate], report)? {
                return Ok(Some(pose));
            }
        }
        let rest = self.score(small, &all[early..], false)?;
        note_scores(report, &rest);
        scored.extend(rest);
        scored.sort_by(|a, b| b.1.total_cmp(&a.1));
        let tries = distinct_best(&scored, s.refine_tries.max(1), s.step_xy, s.step_yaw_deg);
        self.refine_in_turn(query, &tries, report)
    }

    /// The coarse grid over the whole range, then round by round the fine grid around the
    /// next `coarse_keep` distinct coarse places, best first, and the best distinct fine
    /// candidates refined; a round runs only when every refinement before it failed, so a
    /// query costs more only where the coarse grid ranked a look-alike over the truth.
    fn search_coarse_to_fine(
        &mut self,
        s: &SearchConfig,
        small: &[f32],
        prior: &CameraToWorld,
        query: &QueryAtLevel,
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        let (coarse_xy, coarse_yaw) = (
            s.step_xy * s.coarse_factor,
            s.step_yaw_deg * s.coarse_factor,
        );
        let coarse = grid_within(prior, s.range_xy, coarse_xy, coarse_yaw, s.yaw_range_deg);
        let mut ranked = self.score(small, &coarse, true)?;
        note_scores(report, &ranked);
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        let keep = s.coarse_keep.max(1);
        let mut searched: Vec<CameraToWorld> = Vec::new();
        let mut tried: Vec<(CameraToWorld, f32)> = Vec::new();
        for round in 0..s.coarse_rounds.max(1) {
            let chunk = next_places(&ranked, &searched, keep, coarse_xy, coarse_yaw);
            if chunk.is_empty() {
                break;
            }
            searched.extend(chunk.iter().map(|c| c.0));
            let mut scored = chunk.to_vec();
            for (centre, ncc) in &chunk {
                let c = centre.centre();
                tracing::debug!(
                    "round {round}: the coarse place at x {:.2} y {:.2} yaw {:.1} (NCC {ncc:.3})",
                    c.x,
                    c.y,
                    yaw(centre).to_degrees()
                );
                let fine: Vec<_> = grid(centre, coarse_xy / 2.0, s.step_xy, s.step_yaw_deg)
                    .into_iter()
                    .filter(|p| pose_delta(p, centre).1 <= coarse_yaw / 2.0 + 1e-6)
                    .collect();
                let fine_scores = self.score(small, &fine, false)?;
                note_scores(report, &fine_scores);
                scored.extend(fine_scores);
            }
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            // Candidates beside one refined in an earlier round are that hypothesis again.
            scored.retain(|(p, _)| {
                !tried
                    .iter()
                    .any(|(t, _)| same_place(t, p, s.step_xy, s.step_yaw_deg))
            });
            let tries = distinct_best(&scored, s.refine_tries.max(1), s.step_xy, s.step_yaw_deg);
            tracing::debug!(
                "coarse-to-fine round {round}: {} places, {} to refine",
                chunk.len(),
                tries.len()
            );
            if let Some(pose) = self.refine_in_turn(query, &tries, report)? {
                return Ok(Some(pose));
            }
            tried.extend(tries);
        }
        Ok(None)
    }

    /// A hand-held camera's search: the refinement from the prior, and where it fails, the
    /// recovery. A grid over six degrees of freedom is too large to render, so the recovery
    /// climbs: candidates at ±half the search range along each camera axis and turned by
    /// ±half the search turn about each (every pairing of one shift and one turn), ranked
    /// by NCC; then again around the best at half those offsets; then the best distinct
    /// candidates of both rounds are refined in turn. An area of zero range is refinement
    /// only.
    fn search_handheld(
        &mut self,
        s: &SearchConfig,
        small: &[f32],
        prior: &CameraToWorld,
        query: &QueryAtLevel,
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        if let Some(pose) = self.refine_in_turn(query, &[(*prior, f32::NAN)], report)? {
            return Ok(Some(pose));
        }
        if s.range_xy <= 0.0 {
            return Ok(None);
        }
        tracing::debug!(
            "the refinement from the prior failed ({}); recovering",
            report.reason
        );
        let (mut shift, mut turn) = (s.range_xy / 2.0, s.yaw_range_deg / 2.0);
        let mut centre = *prior;
        let mut ranked: Vec<(CameraToWorld, f32)> = Vec::new();
        for _ in 0..RECOVERY_ROUNDS {
            let scored = self.score(small, &offsets_6dof(&centre, shift, turn), false)?;
            note_scores(report, &scored);
            ranked.extend(scored);
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
            centre = ranked[0].0;
            (shift, turn) = (shift / 2.0, turn / 2.0);
        }
        let tries = distinct_best(&ranked, s.refine_tries.max(1), shift * 2.0, turn * 2.0);
        self.refine_in_turn(query, &tries, report)
    }

    /// Refines the candidates in the order given until one succeeds.
    fn refine_in_turn(
        &mut self,
        query: &QueryAtLevel,
        candidates: &[(CameraToWorld, f32)],
        report: &mut Report,
    ) -> Result<Option<CameraToWorld>, RelocError> {
        for &(pose, ncc) in candidates {
            let c = pose.centre();
            tracing::debug!(
                "refining the candidate at x {:.2} y {:.2} yaw {:.1} (NCC {ncc:.3})",
                c.x,
                c.y,
                yaw(&pose).to_degrees()
            );
            let t = Instant::now();
            report.candidates_refined += 1;
            let refined = self.refine(query, pose, report)?;
            report.seconds.refine += t.elapsed().as_secs_f64();
            if refined.is_some() {
                return Ok(refined);
            }
        }
        Ok(None)
    }
}

/// How one refinement ended: a pose, with how many of its steps' renders were made near it
/// (those its joint solve kept), or a failure (the reason is in the report).
enum Refined {
    Pose { pose: CameraToWorld, near: usize },
    Failed,
}

/// Rounds of the hand-held recovery's climb (`Relocalizer::search_handheld`).
const RECOVERY_ROUNDS: usize = 2;

/// `centre` and the poses `shift` metres from it along one of its camera axes or none, and
/// turned by `turn_deg` about one of its camera axes or none: every pairing, 49 poses (7
/// where one of the two is zero).
fn offsets_6dof(centre: &CameraToWorld, shift: f64, turn_deg: f64) -> Vec<CameraToWorld> {
    // An offset of zero size is none: the tracker's recovery may search positions only.
    let axes = |size: f64| {
        let mut v = vec![Vector3::zeros()];
        if size <= 0.0 {
            return v;
        }
        for k in 0..3 {
            for sign in [-1.0, 1.0] {
                let mut a = Vector3::zeros();
                a[k] = sign * size;
                v.push(a);
            }
        }
        v
    };
    let mut out = Vec::with_capacity(49);
    for t in axes(shift) {
        for r in axes(turn_deg.to_radians()) {
            // In the camera's own frame: the pose composed with a motion of the camera.
            let turn = nalgebra::Rotation3::from_scaled_axis(r);
            let motion = Se3::from_rt(*turn.matrix(), t);
            out.push(CameraToWorld(centre.0.compose(&motion)));
        }
    }
    out
}

/// Counts the scored candidates into the report and keeps its best score.
fn note_scores(report: &mut Report, scored: &[(CameraToWorld, f32)]) {
    report.candidates_scored += scored.len();
    for &(_, ncc) in scored {
        // `max` keeps the number where the report's start is NaN.
        report.best_ncc = report.best_ncc.max(ncc);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::kitti360::level_camera;
    use nalgebra::Vector3;

    fn street_camera() -> PinholeCamera {
        PinholeCamera {
            fx: 69.0,
            fy: 69.0,
            cx: 88.0,
            cy: 23.5,
            width: 176,
            height: 47,
        }
    }

    #[test]
    fn the_handheld_offsets_pair_each_shift_with_each_turn_in_the_camera_frame() {
        let centre = CameraToWorld(Se3::from_rt(
            *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).matrix(),
            Vector3::new(1.0, 2.0, 0.5),
        ));
        assert_eq!(offsets_6dof(&centre, 0.25, 0.0).len(), 7);
        let poses = offsets_6dof(&centre, 0.25, 15.0);
        assert_eq!(poses.len(), 49);
        let mut counts = std::collections::BTreeMap::new();
        for p in &poses {
            let (dt, dr) = pose_delta(&centre, p);
            let key = ((dt * 100.0).round() as i64, dr.round() as i64);
            *counts.entry(key).or_insert(0) += 1;
            // A shift along a camera axis: the offset seen from the centre's camera has one
            // non-zero coordinate.
            let local = centre.0.inverse().transform_point(&p.centre());
            let nonzero = local.iter().filter(|v| v.abs() > 1e-9).count();
            assert!(nonzero <= 1, "{local:?}");
        }
        let expected: std::collections::BTreeMap<_, _> =
            [((0, 0), 1), ((0, 15), 6), ((25, 0), 6), ((25, 15), 36)].into();
        assert_eq!(counts, expected);
    }

    #[test]
    fn a_turn_by_the_shift_moves_the_view_that_many_pixels_to_the_right() {
        let cam = street_camera();
        let candidate = level_camera(Vector3::new(3.0, -1.5, 1.6), 0.3);
        // A point straight ahead of the candidate, at the image centre.
        let ahead = candidate.0.transform_point(&Vector3::new(0.0, 0.0, 20.0));
        for shift in [-6, -2, 3, 5] {
            let turned = turned_by_shift(&candidate, shift, cam.fx);
            let seen = turned.inverse().0.transform_point(&ahead);
            let u = cam.project(&seen).unwrap().x;
            assert!(
                (u - (cam.cx + shift as f64)).abs() < 1e-9,
                "shift {shift}: the centre's point lands at {u}"
            );
            let (dt, _) = pose_delta(&candidate, &turned);
            assert!(dt < 1e-12, "a turn in place");
        }
        // A camera looking straight down: a turn about the world's up axis is no shift.
        let down = CameraToWorld(crate::geom::Se3::from_rt(
            nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            Vector3::new(0.0, 0.0, 10.0),
        ));
        assert_eq!(turned_by_shift(&down, 4, cam.fx), down);
    }

    #[test]
    fn the_shift_covers_half_a_yaw_step_and_nothing_with_one_yaw() {
        let cam = street_camera();
        let search = SearchConfig::default();
        // 5 degrees at fx 69: 6.04 pixels.
        assert_eq!(yaw_shift_px(&search, &cam, false), 6);
        // The coarse grid: half its step, 10 degrees: 12.2 pixels.
        assert_eq!(yaw_shift_px(&search, &cam, true), 12);
        let one_yaw = SearchConfig {
            step_yaw_deg: 360.0,
            ..search.clone()
        };
        assert_eq!(yaw_shift_px(&one_yaw, &cam, false), 0);
        let off = SearchConfig {
            yaw_shifts: false,
            ..search
        };
        assert_eq!(yaw_shift_px(&off, &cam, false), 0);
    }

    #[test]
    fn distinct_best_skips_the_neighbours_of_what_it_took() {
        let at =
            |x: f64, yaw_deg: f64| level_camera(Vector3::new(x, 0.0, 1.6), yaw_deg.to_radians());
        // The three best are one place (neighbours on a 2 m, 10 degree grid); then a place
        // 6 m on, then the first place seen from behind.
        let ranked = [
            (at(0.0, 180.0), 0.62),
            (at(2.0, 180.0), 0.61),
            (at(0.0, 170.0), 0.60),
            (at(6.0, 180.0), 0.55),
            (at(0.0, 0.0), 0.50),
            (at(2.0, 0.0), 0.49),
        ];
        let taken = distinct_best(&ranked, 3, 2.0, 10.0);
        let scores: Vec<f32> = taken.iter().map(|t| t.1).collect();
        assert_eq!(scores, [0.62, 0.55, 0.50]);
        assert_eq!(distinct_best(&ranked, 10, 2.0, 10.0).len(), 3);
    }

    #[test]
    fn a_cell_beside_a_look_alike_is_searched_in_the_next_round() {
        let at = |x: f64, y: f64, yaw_deg: f64| {
            level_camera(Vector3::new(x, y, 1.6), yaw_deg.to_radians())
        };
        // A 5 m, 25 degree coarse grid: the look-alike at the origin, the truth's cell its
        // diagonal neighbour one yaw step round, and a third place far off.
        let ranked = [
            (at(0.0, 0.0, 0.0), 0.30),
            (at(5.0, -5.0, 25.0), 0.28),
            (at(20.0, 10.0, 90.0), 0.20),
            (at(0.0, 0.0, 10.0), 0.19),
        ];
        let first = next_places(&ranked, &[], 2, 5.0, 25.0);
        let scores: Vec<f32> = first.iter().map(|p| p.1).collect();
        assert_eq!(scores, [0.30, 0.20], "one place per hypothesis in a round");
        let searched: Vec<_> = first.iter().map(|p| p.0).collect();
        // The origin's other yaw lies within its fine grid (12.5 degrees): not again.
        let second = next_places(&ranked, &searched, 2, 5.0, 25.0);
        let scores: Vec<f32> = second.iter().map(|p| p.1).collect();
        assert_eq!(
            scores,
            [0.28],
            "the neighbour's own cell, which no fine grid reached"
        );
        let mut all = searched;
        all.extend(second.iter().map(|p| p.0));
        assert!(next_places(&ranked, &all, 2, 5.0, 25.0).is_empty());
    }
}
