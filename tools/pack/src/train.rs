//! Training on submaps. The drive is cut into stretches of `submap_length` metres of path;
//! each is trained on its own frames with the Gaussians of the stretch and of `overlap`
//! metres either side, so that a Gaussian at a cut is trained with its neighbours present
//! and no seam shows; afterwards the stretch keeps the Gaussians it owns (nearest frame
//! in the stretch). Stretches are trained one after another, each starting from what the
//! previous one left in its margin.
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
    pub submap_length: f64,
    pub overlap: f64,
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

/// Arc length along the drive of each frame's camera centre.
fn arc_lengths(frames: &[TrainFrame]) -> Vec<f64> {
    let mut s = vec![0.0; frames.len()];
    for i in 1..frames.len() {
        s[i] = s[i - 1] + (frames[i].pose.centre() - frames[i - 1].pose.centre()).norm();
    }
    s
}

/// The arc length of the frame nearest each Gaussian.
fn gaussian_arc(gaussians: &[Gaussian], tree: &KdTree<f64, 3>, s: &[f64]) -> Vec<f64> {
    gaussians
        .iter()
        .map(|g| {
            let m = g.mean.map(|v| v as f64);
            s[tree.nearest_one::<SquaredEuclidean>(&m).item as usize]
        })
        .collect()
}

/// `exposures` holds one per frame, carried from pass to pass.
pub fn train_submaps(
    gpu: &Gpu,
    gaussians: Vec<Gaussian>,
    frames: &[TrainFrame],
    exposures: &mut [Exposure],
    cam: &PinholeCamera,
    cfg: &TrainConfig,
    bar: &gsreloc::progress::Progress,
) -> anyhow::Result<(Vec<Gaussian>, Vec<SubmapReport>)> {
    let s = arc_lengths(frames);
    let mut tree: KdTree<f64, 3> = KdTree::with_capacity(frames.len().max(1));
    for (i, f) in frames.iter().enumerate() {
        let c = f.pose.centre();
        tree.add(&[c.x, c.y, c.z], i as u64);
    }
    let total = s.last().copied().unwrap_or(0.0);
    let n_sub = ((total / cfg.submap_length).ceil() as usize).max(1);
    let mut current = gaussians;
    let mut reports = Vec::new();
    for k in 0..n_sub {
        let (lo, hi) = (
            k as f64 * cfg.submap_length,
            if k + 1 == n_sub {
                f64::INFINITY
            } else {
                (k + 1) as f64 * cfg.submap_length
            },
        );
        let frame_ids: Vec<usize> = (0..frames.len())
            .filter(|&i| s[i] >= lo && s[i] < hi)
            .collect();
        if frame_ids.is_empty() {
            continue;
        }
        // Ownership is decided before training and inherited through densification, so that
        // no Gaussian is lost or doubled by moving across a cut while it trains.
        let arc = gaussian_arc(&current, &tree, &s);
        let (mut inside, mut owner, mut outside) = (Vec::new(), Vec::new(), Vec::new());
        let mut margins = Vec::new();
        for (g, a) in current.iter().zip(&arc) {
            if *a >= lo && *a < hi {
                inside.push(*g);
                owner.push(1);
            } else if *a >= lo - cfg.overlap && *a < hi + cfg.overlap {
                inside.push(*g);
                owner.push(0);
                // The left margin as the previous stretch trained it, the right one for the
                // next stretch to train: this stretch's changes to them are not kept.
                margins.push(*g);
            } else {
                outside.push(*g);
            }
        }
        bar.set_stage(
            &format!("training {}/{}", k + 1, n_sub),
            cfg.iterations as u64,
        );
        let start = std::time::Instant::now();
        let gaussians_in = inside.len();
        let (trained, owner, mut report) = train_one(
            gpu, inside, owner, frames, exposures, &frame_ids, cam, cfg, k, bar,
        )?;
        report.frames = frame_ids.len();
        report.gaussians_in = gaussians_in;
        let owned: Vec<Gaussian> = trained
            .iter()
            .zip(&owner)
            .filter(|(_, &o)| o == 1)
            .map(|(g, _)| *g)
            .collect();
        report.gaussians_out = owned.len();
        report.seconds = start.elapsed().as_secs_f64();
        current = outside;
        current.extend(margins);
        current.extend(owned);
        reports.push(report);
    }
    Ok((current, reports))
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
    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.seed ^ (submap as u64) << 32);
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
