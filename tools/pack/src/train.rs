//! Training on submaps. The drive is cut into stretches of `submap_length` metres of path;
//! each is trained on its own frames with the Gaussians of the stretch and of `overlap`
//! metres either side, so that a Gaussian at a cut is trained with its neighbours present
//! and no seam shows; afterwards the stretch keeps the Gaussians it owns (nearest frame
//! in the stretch). Each stretch starts from the initial Gaussians, its margins too, and
//! needs nothing of another: the stretches are independent jobs, trained one after another
//! in one process or as a job array (`gsreloc-pack plan`, `train`, `merge`).
//!
//! An iteration renders one frame t at training size on the GPU and takes
//! `L = w1 ((1 - λ) L1 + λ D-SSIM) + w2 L_reproj + w3 L_depth` over its static pixels, where
//! the reprojection loss warps image t into frame t+1 through the rendered depth and the
//! depth loss holds that depth to the range sensor's where it hit; the photometric loss
//! sees the render through the frame's learned exposure (`gsreloc::train::exposure`); the backward
//! pass and Adam run on the GPU; densification follows the 3DGS schedule.

use anyhow::Context;
use gsreloc::data::image::RgbImage;
use gsreloc::geom::{CameraToWorld, PinholeCamera};
use gsreloc::gpu::{Arena, Gpu};
use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
use gsreloc::splat::Gaussian;
use gsreloc::train::adam::{AdamConfig, GpuAdam};
use gsreloc::train::densify::{
    camera_extent, densify, reset_opacity, DensifyConfig, DensifyReport, DensifyStats,
};
use gsreloc::train::depth::depth_loss;
use gsreloc::train::exposure::Exposure;
use gsreloc::train::loss::photometric_loss;
use gsreloc::train::reproj::{reprojection_loss, FloatImage};
use kiddo::{KdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};

/// A training frame at training size.
pub struct TrainFrame {
    pub pose: CameraToWorld,
    pub target: RgbImage,
    /// The target as floats in [0, 1] (the reprojection loss samples it).
    pub target_f: Vec<f32>,
    pub mask: Vec<bool>,
    /// The range sensor's depths at training size (pixel index, metres along the camera's
    /// z; the nearest per pixel, static pixels only).
    pub range: Vec<(usize, f32)>,
}

#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// Iterations per submap.
    pub iterations: u32,
    pub lambda: f64,
    pub w_photo: f64,
    pub w_reproj: f64,
    /// Weight of the range-sensor depth loss (w3; 0 turns it off).
    pub w_depth: f64,
    pub densify: DensifyConfig,
    pub adam: AdamConfig,
    /// The mean's learning rate decays exponentially to this fraction by the last iteration.
    pub mean_lr_final: f32,
    /// Room for densification: the renderer holds this many times a submap's Gaussians.
    pub growth: f64,
    pub seed: u64,
}

#[derive(Debug, Clone, Default)]
pub struct SubmapReport {
    pub frames: usize,
    pub gaussians_in: usize,
    pub gaussians_out: usize,
    pub densify: DensifyReport,
    pub final_loss: f64,
    pub seconds: f64,
    /// Seconds spent in: render, losses, backward, densification statistics, Adam, densify.
    pub stage_seconds: [f64; 6],
    /// Device seconds per kernel of the render and the backward pass (timestamp queries),
    /// in the order they first ran.
    pub kernel_seconds: Vec<(&'static str, f64)>,
}

impl SubmapReport {
    fn add_kernel_times(&mut self, timings: &[gsreloc::gpu::DispatchTiming]) {
        for t in timings {
            let s = t.nanoseconds * 1e-9;
            match self.kernel_seconds.iter_mut().find(|(l, _)| *l == t.label) {
                Some((_, acc)) => *acc += s,
                None => self.kernel_seconds.push((t.label, s)),
            }
        }
    }
}

/// The drive's frames as the stretches see them: each frame's arc length along the drive,
/// and a KD-tree over the frames' centres that finds a Gaussian's nearest frame.
pub struct DriveIndex {
    arc: Vec<f64>,
    tree: KdTree<f64, 3>,
}

impl DriveIndex {
    pub fn new(poses: &[CameraToWorld]) -> DriveIndex {
        let mut arc = vec![0.0; poses.len()];
        for i in 1..poses.len() {
            arc[i] = arc[i - 1] + (poses[i].centre() - poses[i - 1].centre()).norm();
        }
        let mut tree: KdTree<f64, 3> = KdTree::with_capacity(poses.len().max(1));
        for (i, p) in poses.iter().enumerate() {
            let c = p.centre();
            tree.add(&[c.x, c.y, c.z], i as u64);
        }
        DriveIndex { arc, tree }
    }

    /// The arc length of the frame nearest each Gaussian: what decides its owner, found
    /// once for every stretch's window.
    pub fn arcs_of(&self, gaussians: &[Gaussian]) -> Vec<f64> {
        gaussians
            .iter()
            .map(|g| {
                let m = g.mean.map(|v| v as f64);
                self.arc[self.tree.nearest_one::<SquaredEuclidean>(&m).item as usize]
            })
            .collect()
    }

    /// The stretches of `submap_length` metres that hold a frame, in order along the drive.
    pub fn stretches(&self, submap_length: f64) -> Vec<Stretch> {
        let total = self.arc.last().copied().unwrap_or(0.0);
        let n = ((total / submap_length).ceil() as usize).max(1);
        (0..n)
            .map(|k| {
                let lo = k as f64 * submap_length;
                let hi = if k + 1 == n {
                    f64::INFINITY
                } else {
                    (k + 1) as f64 * submap_length
                };
                let frames = (0..self.arc.len())
                    .filter(|&i| self.arc[i] >= lo && self.arc[i] < hi)
                    .collect();
                Stretch {
                    index: k,
                    lo,
                    hi,
                    frames,
                }
            })
            .filter(|st| !st.frames.is_empty())
            .collect()
    }
}

impl Stretch {
    /// The Gaussians the stretch trains: those it owns (arc in `[lo, hi)`, owner 1) and those
    /// of `overlap` metres either side (owner 0), in the order of `gaussians`; `arcs` are
    /// theirs ([`DriveIndex::arcs_of`]).
    pub fn window(
        &self,
        gaussians: &[Gaussian],
        arcs: &[f64],
        overlap: f64,
    ) -> (Vec<Gaussian>, Vec<u32>) {
        let (mut inside, mut owner) = (Vec::new(), Vec::new());
        for (g, &a) in gaussians.iter().zip(arcs) {
            if a >= self.lo && a < self.hi {
                inside.push(*g);
                owner.push(1);
            } else if a >= self.lo - overlap && a < self.hi + overlap {
                inside.push(*g);
                owner.push(0);
            }
        }
        (inside, owner)
    }
}

/// The seed of stretch `index`'s training, from the bake's.
pub fn stretch_seed(seed: u64, index: usize) -> u64 {
    seed ^ (index as u64) << 32
}

/// One submap's stretch of the drive: its index along it, its arc lengths and its frames
/// (indices into the training frames).
#[derive(Debug, Clone, PartialEq)]
pub struct Stretch {
    pub index: usize,
    pub lo: f64,
    pub hi: f64,
    pub frames: Vec<usize>,
}

/// The Gaussians a stretch keeps: those it owns. Ownership is decided before training and
/// inherited through densification, so that no Gaussian is lost or doubled by moving
/// across a cut while it trains.
pub fn owned(gaussians: &[Gaussian], owner: &[u32]) -> Vec<Gaussian> {
    gaussians
        .iter()
        .zip(owner)
        .filter(|(_, &o)| o == 1)
        .map(|(g, _)| *g)
        .collect()
}

/// One pass of training over a stretch's window (`window`, `owner` from
/// [`Stretch::window`]); `exposures` holds one per training frame, carried from pass to
/// pass. Returns the trained window with its owners.
#[allow(clippy::too_many_arguments)]
pub fn train_stretch(
    gpu: &Gpu,
    (window, owner): (Vec<Gaussian>, Vec<u32>),
    st: &Stretch,
    frames: &[TrainFrame],
    exposures: &mut [Exposure],
    cam: &PinholeCamera,
    cfg: &TrainConfig,
    bar: &gsreloc::progress::Progress,
) -> anyhow::Result<(Vec<Gaussian>, Vec<u32>, SubmapReport)> {
    let start = std::time::Instant::now();
    let gaussians_in = window.len();
    let (trained, owner, mut report) = train_one(
        gpu, window, owner, frames, exposures, &st.frames, cam, cfg, st.index, bar,
    )?;
    report.frames = st.frames.len();
    report.gaussians_in = gaussians_in;
    report.gaussians_out = owner.iter().filter(|&&o| o == 1).count();
    report.seconds = start.elapsed().as_secs_f64();
    Ok((trained, owner, report))
}

/// The GPU state of one submap's training.
struct Trainer {
    adam: GpuAdam,
    splat: GpuSplatter,
    _arena: Arena,
}

#[allow(clippy::too_many_arguments)]
fn train_one(
    gpu: &Gpu,
    gaussians: Vec<Gaussian>,
    mut owner: Vec<u32>,
    frames: &[TrainFrame],
    exposures: &mut [Exposure],
    ids: &[usize],
    cam: &PinholeCamera,
    cfg: &TrainConfig,
    submap: usize,
    bar: &gsreloc::progress::Progress,
) -> anyhow::Result<(Vec<Gaussian>, Vec<u32>, SubmapReport)> {
    let mut report = SubmapReport::default();
    if gaussians.is_empty() || cfg.iterations == 0 {
        return Ok((gaussians, owner, report));
    }
    let capacity = ((gaussians.len() as f64 * cfg.growth) as usize).max(gaussians.len());
    let caps = SplatCapacities::single_view(capacity, cam.width, cam.height);
    let mut arena_caps = caps.arena(2 * capacity as u64 * gsreloc::splat::gaussian::GAUSSIAN_BYTES);
    arena_caps.host_visible += GpuAdam::host_bytes(capacity as u32);
    let arena = Arena::new(gpu, arena_caps)?;
    let mut splat = GpuSplatter::new(gpu, &arena, caps)?;
    splat.upload_gaussians(&gaussians)?;
    let adam = GpuAdam::new(gpu, &arena, &splat)?;
    let mut t = Trainer {
        adam,
        splat,
        _arena: arena,
    };
    let centres: Vec<_> = ids.iter().map(|&i| frames[i].pose.centre()).collect();
    let extent = camera_extent(&centres);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(stretch_seed(cfg.seed, submap));
    let px = (cam.width * cam.height) as usize;
    let mut d_colour = vec![0.0f32; 3 * px];
    let (mut d_depth, mut d_alpha) = (vec![0.0f32; px], vec![0.0f32; px]);
    let mut stats = DensifyStats::new(capacity);
    let (mut grads, mut visible) = (Vec::new(), Vec::new());
    let mut smoothed = f64::NAN;
    for it in 1..=cfg.iterations {
        let fi = ids[rng.random_range(0..ids.len())];
        let tf = &frames[fi];
        let mut clock = std::time::Instant::now();
        let mut lap = |k: usize, report: &mut SubmapReport| {
            report.stage_seconds[k] += clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
        };
        let rendered = t.splat.render(cam, &[tf.pose.inverse()])?;
        report.add_kernel_times(&rendered.timings);
        let img = t.splat.read_view(0)?;
        lap(0, &mut report);
        // The loss sees the render through this image's exposure, which learns beside the map.
        let exposure = &mut exposures[fi];
        let exposed = exposure.apply(&img.colour);
        let photo = photometric_loss(&exposed, &tf.target, &tf.mask, cfg.lambda, &mut d_colour);
        let d_exposure = exposure.backward(&img.colour, &mut d_colour);
        exposure.step(d_exposure.map(|g| g * cfg.w_photo as f32));
        if cfg.w_photo != 1.0 {
            d_colour.iter_mut().for_each(|g| *g *= cfg.w_photo as f32);
        }
        d_depth.iter_mut().for_each(|g| *g = 0.0);
        d_alpha.iter_mut().for_each(|g| *g = 0.0);
        let mut loss = cfg.w_photo * photo.total;
        if cfg.w_reproj > 0.0 {
            // The next frame of the drive (the previous one at its end).
            let ni = if fi + 1 < frames.len() {
                fi + 1
            } else {
                fi.saturating_sub(1)
            };
            if ni != fi {
                let nf = &frames[ni];
                let r = reprojection_loss(
                    cam,
                    &img.depth,
                    &img.alpha,
                    &float_image(tf),
                    &tf.mask,
                    &tf.pose,
                    &float_image(nf),
                    &nf.mask,
                    &nf.pose,
                    cfg.w_reproj,
                    &mut d_depth,
                );
                loss += cfg.w_reproj * r.loss;
            }
        }
        if cfg.w_depth > 0.0 {
            let r = depth_loss(&img.depth, &img.alpha, &tf.range, cfg.w_depth, &mut d_depth);
            loss += cfg.w_depth * r.loss;
        }
        lap(1, &mut report);
        let timings = t.splat.backward_on_device(&d_colour, &d_depth, &d_alpha)?;
        report.add_kernel_times(timings);
        lap(2, &mut report);
        if it < cfg.densify.stop {
            t.splat.read_mean_gradients(&mut grads, &mut visible)?;
            stats.add_view(&grads, &visible, cam.width, cam.height);
        }
        lap(3, &mut report);
        let decay = cfg.mean_lr_final.powf(it as f32 / cfg.iterations as f32);
        let adam_cfg = AdamConfig {
            lr_mean: cfg.adam.lr_mean * decay,
            ..cfg.adam
        };
        t.adam.step(&adam_cfg, t.splat.gaussian_count())?;
        lap(4, &mut report);
        if cfg.densify.densifies_at(it) {
            let r = densify_on_gpu(&mut t, &stats, &mut owner, cfg, extent, capacity, &mut rng)?;
            report.densify.cloned += r.cloned;
            report.densify.split += r.split;
            report.densify.pruned += r.pruned;
            report.densify.refused += r.refused;
            stats = DensifyStats::new(capacity);
        }
        if cfg.densify.resets_at(it) {
            let mut g = t.splat.download_gaussians()?;
            reset_opacity(&mut g, cfg.densify.reset_opacity);
            t.splat.upload_gaussians(&g)?;
        }
        lap(5, &mut report);
        smoothed = if smoothed.is_nan() {
            loss
        } else {
            0.95 * smoothed + 0.05 * loss
        };
        bar.set_position(it as u64);
        bar.set_message(format!(
            "loss {smoothed:.4}, {} Gaussians",
            t.splat.gaussian_count()
        ));
    }
    report.final_loss = smoothed;
    let out = t
        .splat
        .download_gaussians()
        .context("reading the trained Gaussians")?;
    Ok((out, owner, report))
}

fn float_image(f: &TrainFrame) -> FloatImage<'_> {
    FloatImage {
        width: f.target.width,
        height: f.target.height,
        data: &f.target_f,
    }
}

fn densify_on_gpu(
    t: &mut Trainer,
    stats: &DensifyStats,
    owner: &mut Vec<u32>,
    cfg: &TrainConfig,
    extent: f32,
    capacity: usize,
    rng: &mut impl Rng,
) -> anyhow::Result<DensifyReport> {
    let n = t.splat.gaussian_count();
    let mut g = t.splat.download_gaussians()?;
    let [mut m1, mut m2] = t.adam.download_moments(n)?;
    // The statistics are sized for the capacity; densify reads the first `n`.
    let r = densify(
        &mut g,
        &mut [&mut m1, &mut m2],
        owner,
        stats,
        &cfg.densify,
        extent,
        capacity,
        rng,
    );
    t.splat.upload_gaussians(&g)?;
    t.adam.upload_moments([&m1, &m2])?;
    Ok(r)
}
