//! `gsreloc-pack`: a drive in, a map out. Stages: the colourised point cloud, the initial
//! Gaussians, the tile set (and optionally a PLY), then the held-out frames rendered and
//! compared with the real ones.
//!
//! Training (see `train.rs`) runs on submaps along the drive: photometric, reprojection and
//! (optionally) range-sensor depth losses over static pixels, backward and Adam on the GPU,
//! 3DGS densification.

mod shard;
mod train;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use gsreloc::data::image::RgbImage;
use gsreloc::data::kitti360::{labels, Kitti360};
use gsreloc::data::manifest::{parse_range, Manifest};
use gsreloc::data::rgbd::RgbdDataset;
use gsreloc::eval::photometric::{median_depth_error, psnr, with_fitted_exposure};
use gsreloc::geom::{CameraToWorld, PinholeCamera, Se3};
use gsreloc::gpu::{Arena, Gpu, GpuConfig};
use gsreloc::map::cloud::{kitti360_cloud, rgbd_cloud, CloudConfig};
use gsreloc::map::init::{gaussians_from_points, InitConfig};
use gsreloc::map::road::{kitti360_road, RoadGrid};
use gsreloc::map::signature::{self, SigningKey};
use gsreloc::map::tileset::{stage_tileset, write_road, Source, Staged, TileSet};
use gsreloc::progress::Progress;
use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
use gsreloc::splat::{ply, Gaussian};
use gsreloc::train::adam::AdamConfig;
use gsreloc::train::densify::DensifyConfig;
use gsreloc::train::depth::nearest_per_pixel;
use gsreloc::train::exposure::Exposure;
use train::DriveIndex;

#[derive(Parser, Clone, serde::Serialize, serde::Deserialize)]
#[command(
    name = "gsreloc-pack",
    about = "Builds a gsreloc map from a drive and bakes its tiles",
    after_help = "The same bake as a job array: `gsreloc-pack plan ARGS --out PLAN.json`, \
`gsreloc-pack train --plan PLAN.json --job I --out shards/I` for each job, then \
`gsreloc-pack merge --plan PLAN.json shards/* --out DIR` (see tools/slurm/)."
)]
struct Args {
    /// Dataset root: KITTI-360 layout (or 7-Scenes with --rgbd).
    #[arg(long)]
    dataset: PathBuf,
    /// The dataset is a 7-Scenes RGB-D folder.
    #[arg(long)]
    rgbd: bool,
    /// KITTI-360 sequence (default: the dataset manifest's).
    #[arg(long)]
    seq: Option<String>,
    /// Frames `a-b` (default: the manifest's map drive; all frames for RGB-D).
    #[arg(long)]
    frames: Option<String>,
    /// The tile set to write, e.g. maptiles/town.
    #[arg(long)]
    out: PathBuf,
    /// Also export the Gaussians as a 3DGS PLY.
    #[arg(long)]
    ply: Option<PathBuf>,
    /// Sign the baked set with this secret key (`gsreloc keygen`): an ed25519 signature
    /// over the SHA-256 of every file, checked by `gsreloc track --trusted-key`.
    #[arg(long)]
    sign: Option<PathBuf>,
    /// Voxel edge of the point cloud, metres.
    #[arg(long, default_value_t = 0.05)]
    voxel: f64,
    /// Use every n-th scan.
    #[arg(long, default_value_t = 2)]
    scan_stride: usize,
    /// Nearest range return used, metres (default 2 for LiDAR, 0.3 for RGB-D).
    #[arg(long)]
    min_range: Option<f64>,
    /// Farthest range return used, metres.
    #[arg(long, default_value_t = 45.0)]
    max_range: f64,
    /// Voxel edge of the facade points completed above the LiDAR's view, metres (0: none).
    #[arg(long, default_value_t = 0.2)]
    facade_voxel: f64,
    /// Initial opacity of every Gaussian.
    #[arg(long, default_value_t = 0.1)]
    init_opacity: f64,
    /// A Gaussian on a planar neighbourhood starts as a disc this much thinner along the
    /// normal than in the plane (1: isotropic, as the 3DGS paper).
    #[arg(long, default_value_t = 0.1)]
    init_flatness: f64,
    /// Every n-th frame is held out (used neither for geometry nor colour) and evaluated.
    #[arg(long, default_value_t = 10)]
    holdout: usize,
    /// Training iterations (0: the map is the initialisation).
    #[arg(long, default_value_t = 1000)]
    iterations: u32,
    /// Training renders at 1/n of the image size.
    #[arg(long, default_value_t = 2)]
    train_downsample: u32,
    /// A second pass of this many iterations per submap at 1/--fine-downsample size, from
    /// the first pass's Gaussians, without densification and with the means' final rate
    /// (0: none). Small images train fast but blur what a full-size render shows.
    #[arg(long, default_value_t = 0)]
    fine_iterations: u32,
    #[arg(long, default_value_t = 2)]
    fine_downsample: u32,
    /// The log-scales' rate in the second pass (default: --lr-scale).
    #[arg(long)]
    fine_lr_scale: Option<f32>,
    /// Start from this baked map's Gaussians instead of the drive's point cloud (a map of
    /// the same drive): `--iterations 0 --fine-iterations N --fine-downsample 1` trains it
    /// further at full size without rebuilding it.
    #[arg(long)]
    from_map: Option<PathBuf>,
    /// Weight of D-SSIM in the photometric loss.
    #[arg(long, default_value_t = 0.2)]
    lambda: f64,
    /// Weight of the photometric loss (w1).
    #[arg(long, default_value_t = 1.0)]
    w_photo: f64,
    /// Weight of the reprojection loss (w2; 0 turns it off).
    #[arg(long, default_value_t = 0.5)]
    w_reproj: f64,
    /// Weight of the range-sensor depth loss (w3: the rendered depth against the LiDAR's,
    /// or the RGB-D depth, of each training frame; 0 turns it off).
    #[arg(long, default_value_t = 0.0)]
    w_depth: f64,
    /// Submap length along the drive, metres.
    #[arg(long, default_value_t = 120.0)]
    submap_length: f64,
    /// Gaussians this far beyond a submap's ends train with it, metres.
    #[arg(long, default_value_t = 30.0)]
    overlap: f64,
    /// Densify every n iterations from --densify-from until --densify-until.
    #[arg(long, default_value_t = 100)]
    densify_every: u32,
    #[arg(long, default_value_t = 300)]
    densify_from: u32,
    #[arg(long, default_value_t = 15000)]
    densify_until: u32,
    /// View-space positional gradient above which a Gaussian densifies.
    #[arg(long, default_value_t = 2e-4)]
    grad_threshold: f32,
    /// Reset opacities every n iterations (0: never).
    #[arg(long, default_value_t = 3000)]
    opacity_reset_every: u32,
    /// Learning rate of the Gaussian means at the first iteration, metres per step (it decays
    /// to 1/100 by the last): LiDAR places the points to centimetres, so they should not
    /// wander far.
    #[arg(long, default_value_t = 1.6e-4 * 20.0)]
    lr_mean: f32,
    /// Adam's learning rate of the log-scales: three times 3DGS's, because a submap trains
    /// for a few hundred iterations of one view each, not 30,000 (held-out PSNR on 60-frame
    /// stretches at 200 iterations: +2.2 and +1.1 dB over 3DGS's rate, depth error 2.5 ->
    /// 3.2%; six times grew needles and 4.4-4.8% depth error).
    #[arg(long, default_value_t = 3.0 * AdamConfig::default().lr_scale)]
    lr_scale: f32,
    /// The rotation quaternion's, the colour's and the opacity logit's (3DGS's by default).
    #[arg(long, default_value_t = AdamConfig::default().lr_rotation)]
    lr_rotation: f32,
    #[arg(long, default_value_t = AdamConfig::default().lr_colour)]
    lr_colour: f32,
    #[arg(long, default_value_t = AdamConfig::default().lr_opacity)]
    lr_opacity: f32,
    /// Densification may grow a submap's Gaussians to this many times their number.
    #[arg(long, default_value_t = 1.5)]
    growth: f64,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Write each held-out frame, the real image above the render, as a PNG into this folder.
    #[arg(long)]
    renders: Option<PathBuf>,
    /// Only (re)build the road's height grid from the drive's LiDAR and add it to the map
    /// already at --out (same drive), leaving its Gaussians as they are: what a map baked
    /// before the road grid needs for the tracker to hold its height to the measured road.
    #[arg(long)]
    road_only: bool,
}

/// The real image above the rendered one.
fn write_comparison(
    path: &std::path::Path,
    real: &RgbImage,
    rendered: &[[f32; 3]],
) -> anyhow::Result<()> {
    let (w, h) = (real.width, real.height);
    let mut out = image::RgbImage::new(w, 2 * h);
    for (k, px) in real.data.chunks_exact(3).enumerate() {
        let (x, y) = (k as u32 % w, k as u32 / w);
        out.put_pixel(x, y, image::Rgb([px[0], px[1], px[2]]));
        let c = rendered[k].map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
        out.put_pixel(x, y + h, image::Rgb(c));
    }
    out.save(path)
        .with_context(|| format!("{}: cannot write", path.display()))
}

/// Box-filters an image by an integer factor; a mask pixel survives if its whole block does.
fn downsample(img: &RgbImage, keep: &dyn Fn(usize) -> bool, f: u32) -> (RgbImage, Vec<bool>) {
    let (w, h) = (img.width / f, img.height / f);
    let mut out = RgbImage::new(w, h);
    let mut mask = vec![true; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0u32; 3];
            let mut all = true;
            for dy in 0..f {
                for dx in 0..f {
                    let k = ((y * f + dy) * img.width + x * f + dx) as usize;
                    for (a, &v) in acc.iter_mut().zip(&img.data[3 * k..3 * k + 3]) {
                        *a += v as u32;
                    }
                    all &= keep(k);
                }
            }
            let o = (y * w + x) as usize;
            for (d, a) in out.data[3 * o..3 * o + 3].iter_mut().zip(acc) {
                *d = (a / (f * f)) as u8;
            }
            mask[o] = all;
        }
    }
    (out, mask)
}

/// The LiDAR scan of frame `f` in camera 0's image at full size: (x, y, depth along the
/// camera's z) of each point that lands inside it.
fn scan_pixels(d: &Kitti360, f: u32, velo_to_cam: &Se3) -> anyhow::Result<Vec<(u32, u32, f32)>> {
    let cam = d.camera();
    Ok(d.load_scan(f)?
        .iter()
        .filter_map(|p| {
            let pc = velo_to_cam.transform_point(&nalgebra::Vector3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            let uv = cam.project(&pc)?;
            cam.contains(&uv)
                .then_some((uv.x as u32, uv.y as u32, pc.z as f32))
        })
        .collect())
}

/// The range sensor's depths of frame `i` at 1/`f` size (`width` wide), the nearest per
/// pixel, where `mask` (static pixels) holds.
fn range_at_size(
    data: &Data,
    i: u32,
    f: u32,
    width: u32,
    mask: &[bool],
) -> anyhow::Result<Vec<(usize, f32)>> {
    let full: Vec<(u32, u32, f32)> = match data {
        Data::Kitti(d) => scan_pixels(d, i, &d.calibration.velo_to_cam())?,
        Data::Rgbd(d) => {
            let depth = d.load_depth(i)?;
            let w = depth.width as usize;
            depth
                .data
                .iter()
                .enumerate()
                .map(|(k, &z)| ((k % w) as u32, (k / w) as u32, z))
                .collect()
        }
    };
    let f = f.max(1);
    let mut range = nearest_per_pixel(width, full.into_iter().map(|(x, y, z)| (x / f, y / f, z)));
    range.retain(|&(k, _)| mask.get(k).copied().unwrap_or(false));
    Ok(range)
}

/// A stage's progress: a bar on a terminal, a line every 30 s in a log.
fn bar(stage: &str) -> Progress {
    Progress::new(stage, 0)
}

/// Frames of a drive split into the ones used and the held-out ones.
fn split(frames: &[u32], holdout: usize) -> (Vec<u32>, Vec<u32>) {
    let h = holdout.max(2);
    let (mut used, mut held) = (Vec::new(), Vec::new());
    for (i, &f) in frames.iter().enumerate() {
        if i % h == h / 2 {
            held.push(f);
        } else {
            used.push(f);
        }
    }
    (used, held)
}

/// The drive being packed.
enum Data {
    Kitti(Box<Kitti360>),
    Rgbd(RgbdDataset),
}

/// The mean colour of the sky pixels of every 10th frame (None without semantics): the
/// background the map's renders are composited on.
fn sky_colour(data: &Data, frames: &[u32]) -> anyhow::Result<Option<[f32; 3]>> {
    let Data::Kitti(d) = data else {
        return Ok(None);
    };
    let (mut sum, mut n) = ([0f64; 3], 0u64);
    for &f in frames.iter().step_by(10) {
        let Some(sem) = d.load_semantic(f)? else {
            continue;
        };
        let img = d.load_image(f)?;
        for (k, &l) in sem.data.iter().enumerate() {
            if l == labels::SKY {
                for (c, s) in sum.iter_mut().enumerate() {
                    *s += img.data[3 * k + c] as f64 / 255.0;
                }
                n += 1;
            }
        }
    }
    Ok((n > 0).then(|| sum.map(|s| (s / n as f64) as f32)))
}

/// The training frames at 1/`f` size, in drive order, with their static-pixel masks (and,
/// `with_range`, the range sensor's depths).
fn load_training_frames(
    drive: &Drive,
    cam: &PinholeCamera,
    f: u32,
    with_range: bool,
) -> anyhow::Result<Vec<train::TrainFrame>> {
    let (data, used) = (&drive.data, &drive.used);
    let load_bar = bar("training images");
    load_bar.set_length(used.len() as u64);
    let mut frames = Vec::new();
    for &i in used {
        let (pose, img, keep): (CameraToWorld, RgbImage, Box<dyn Fn(usize) -> bool>) = match data {
            Data::Kitti(d) => {
                let fr = d.frame(i).context("training frame")?;
                let sem = d.load_semantic(i)?;
                (
                    fr.cam_to_world,
                    d.load_image(i)?,
                    Box::new(move |k| {
                        sem.as_ref().is_none_or(|s| {
                            s.data[k] != labels::SKY && !labels::is_movable(s.data[k])
                        })
                    }),
                )
            }
            Data::Rgbd(d) => {
                let fr = d
                    .frames
                    .iter()
                    .find(|x| x.index == i)
                    .context("training frame")?;
                (fr.cam_to_world, d.load_color(i)?, Box::new(|_| true))
            }
        };
        let (target, mask) = downsample(&img, &*keep, f);
        anyhow::ensure!(
            target.width == cam.width && target.height == cam.height,
            "training image {}x{} against a camera of {}x{}",
            target.width,
            target.height,
            cam.width,
            cam.height
        );
        let target_f = target.data.iter().map(|&v| v as f32 / 255.0).collect();
        let range = if with_range {
            range_at_size(data, i, f, cam.width, &mask)?
        } else {
            Vec::new()
        };
        frames.push(train::TrainFrame {
            pose,
            target,
            target_f,
            mask,
            range,
        });
        load_bar.inc(1);
    }
    load_bar.finish();
    Ok(frames)
}

struct Eval {
    psnr: Vec<f64>,
    /// PSNR with the held-out image's own exposure fitted (`with_fitted_exposure`).
    psnr_exposed: Vec<f64>,
    /// PSNR at the training size, against the real image box-filtered to it.
    psnr_train_size: Vec<f64>,
    depth: Vec<f64>,
}

impl Eval {
    /// Renders at the training size and scores it against `real` filtered to that size.
    fn add_train_size(
        &mut self,
        r: &mut Renderer,
        cam: &PinholeCamera,
        pose: &CameraToWorld,
        real: &RgbImage,
        keep: &dyn Fn(usize) -> bool,
        f: u32,
    ) -> anyhow::Result<()> {
        let img = r.render(cam, pose)?;
        let (small, mask) = downsample(real, keep, f);
        self.psnr_train_size
            .extend(psnr(&img.colour, &small, |k| mask[k]));
        Ok(())
    }
}

/// One line on the road grid written into `dir`.
fn road_summary(dir: &std::path::Path, road: &RoadGrid) -> String {
    let (_, cell, nx, ny, z) = road.parts();
    let known = z.iter().filter(|v| v.is_finite()).count();
    format!(
        "{}: road grid of {nx} x {ny} cells of {cell} m, {known} with a height",
        dir.join("road.bin").display()
    )
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn main() -> anyhow::Result<()> {
    gsreloc::progress::end_quietly_on_closed_pipe();
    let mut argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    let command = argv.get(1).and_then(|a| a.to_str()).map(str::to_owned);
    match command.as_deref() {
        Some(c @ ("plan" | "jobs" | "train" | "merge" | "compare" | "convert")) => {
            argv.remove(1);
            argv[0] = format!("gsreloc-pack {c}").into();
            match c {
                "plan" => shard::plan(Args::parse_from(argv)),
                "jobs" => shard::jobs(shard::JobsArgs::parse_from(argv)),
                "train" => shard::train(shard::TrainArgs::parse_from(argv)),
                "merge" => shard::merge(shard::MergeArgs::parse_from(argv)),
                "convert" => convert(ConvertArgs::parse_from(argv)),
                _ => shard::compare(shard::CompareArgs::parse_from(argv)),
            }
        }
        _ => bake(Args::parse()),
    }
}

/// The whole bake in one process: every stretch of the drive trained, one after another,
/// then the tile set written and the held-out frames scored. The sharded bake (`plan`,
/// `train` for each job, `merge`) does the same work, a job per stretch.
fn bake(a: Args) -> anyhow::Result<()> {
    // The key is read first: a bad key file fails now, not after the training.
    let signing_key = read_signing_key(&a)?;
    let drive = Drive::open(&a)?;
    if a.road_only {
        return road_only(&a, &drive, signing_key.as_ref());
    }
    let start = initial_gaussians(&a, &drive)?;
    let gpu = Gpu::new(&GpuConfig::default())?;
    let index = DriveIndex::new(&drive.poses()?);
    let stretches = index.stretches(a.submap_length);
    let jobs = train_stretches(&gpu, &a, &drive, &start.gaussians, &index, &stretches)?;
    let start_s = [start.cloud_s, start.init_s];
    write_map(
        &gpu,
        &a,
        &a.out,
        &drive,
        &jobs,
        start_s,
        signing_key.as_ref(),
    )
}

#[derive(Parser)]
struct ConvertArgs {
    /// A tile set of format version 1.
    #[arg(long)]
    map: PathBuf,
    /// Where the set of this version goes (the same folder: replaced in one rename).
    #[arg(long)]
    out: PathBuf,
    /// Sign the converted set with this secret key.
    #[arg(long)]
    sign: Option<PathBuf>,
}

/// `gsreloc-pack convert --map OLD --out NEW`: a set of version 1 written as one of this
/// version (its voxels grouped into regions), its Gaussians, road and source as they were.
fn convert(c: ConvertArgs) -> anyhow::Result<()> {
    let key = c
        .sign
        .as_deref()
        .map(signature::read_signing_key)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let old = gsreloc::map::tileset::read_version_1(&c.map)?;
    let m = &old.manifest;
    let staged = stage_tileset(&c.out, &old.gaussians, m.voxel_size, m.source.clone())?;
    if let Some(road) = &old.road {
        write_road(staged.path(), road)?;
    }
    match &key {
        Some(key) => signature::sign(staged.path(), key).map_err(anyhow::Error::msg)?,
        None if c.map.join(signature::SIGNATURE_FILE).exists() => eprintln!(
            "warning: {}'s signature covers the old files: the converted set is unsigned (sign it with --sign)",
            c.map.display()
        ),
        None => {}
    }
    let new = staged.commit()?;
    println!(
        "{} (version 1, {} voxels) -> {} (version {}: {} regions of {} m, {} voxels, {} Gaussians{})",
        c.map.display(),
        m.voxels,
        c.out.display(),
        new.version,
        new.regions,
        new.region_size,
        new.voxels,
        new.gaussians,
        if old.road.is_some() { ", its road" } else { "" }
    );
    Ok(())
}

fn read_signing_key(a: &Args) -> anyhow::Result<Option<SigningKey>> {
    a.sign
        .as_deref()
        .map(signature::read_signing_key)
        .transpose()
        .map_err(anyhow::Error::msg)
}

/// The drive a bake reads: its frames, those used for the map and those held out.
struct Drive {
    data: Data,
    source: Source,
    used: Vec<u32>,
    held: Vec<u32>,
    cloud: CloudConfig,
}

impl Drive {
    fn open(a: &Args) -> anyhow::Result<Drive> {
        let cloud = CloudConfig {
            voxel: a.voxel,
            scan_stride: a.scan_stride,
            max_range: a.max_range,
            min_range: a.min_range.unwrap_or(if a.rgbd { 0.3 } else { 2.0 }),
            facade_voxel: a.facade_voxel,
            ..CloudConfig::default()
        };
        let (data, source) = if a.rgbd {
            let range = a
                .frames
                .as_deref()
                .map(parse_range)
                .transpose()
                .map_err(anyhow::Error::msg)?;
            let d = RgbdDataset::open(&a.dataset, range)?;
            let frames = a.frames.clone().unwrap_or_else(|| {
                format!(
                    "{}-{}",
                    d.frames.first().map(|f| f.index).unwrap_or(0),
                    d.frames.last().map(|f| f.index).unwrap_or(0)
                )
            });
            let source = Source {
                dataset: a.dataset.display().to_string(),
                sequence: gsreloc::map::tileset::HANDHELD_SEQUENCE.into(),
                frames,
                camera: None,
                background: None,
            };
            (Data::Rgbd(d), source)
        } else {
            let manifest = Manifest::read(&a.dataset).ok();
            let seq = a
                .seq
                .clone()
                .or_else(|| manifest.as_ref().map(|m| m.sequence.clone()))
                .context("--seq is needed: the dataset has no gsreloc_dataset.toml")?;
            let frames = a
                .frames
                .clone()
                .or_else(|| {
                    manifest
                        .as_ref()
                        .and_then(|m| m.drives.get("map").map(|d| d.frames.clone()))
                })
                .context("--frames is needed: the manifest names no map drive")?;
            let range = parse_range(&frames).map_err(anyhow::Error::msg)?;
            let d = Kitti360::open(&a.dataset, &seq, Some(range))?;
            let source = Source {
                dataset: a.dataset.display().to_string(),
                sequence: seq,
                frames,
                camera: None,
                background: None,
            };
            (Data::Kitti(Box::new(d)), source)
        };
        let all: Vec<u32> = match &data {
            Data::Kitti(d) => d.frames.iter().map(|f| f.index).collect(),
            Data::Rgbd(d) => d.frames.iter().map(|f| f.index).collect(),
        };
        anyhow::ensure!(
            all.len() >= 2,
            "{}: fewer than two posed frames in {}",
            a.dataset.display(),
            source.frames
        );
        let (used, held) = split(&all, a.holdout);
        Ok(Drive {
            data,
            source,
            used,
            held,
            cloud,
        })
    }

    fn camera(&self) -> PinholeCamera {
        match &self.data {
            Data::Kitti(d) => d.camera(),
            Data::Rgbd(d) => d.camera,
        }
    }

    /// The poses of the frames the map is made from, in order.
    fn poses(&self) -> anyhow::Result<Vec<CameraToWorld>> {
        self.used
            .iter()
            .map(|&i| {
                let pose = match &self.data {
                    Data::Kitti(d) => d.frame(i).map(|f| f.cam_to_world),
                    Data::Rgbd(d) => d
                        .frames
                        .iter()
                        .find(|x| x.index == i)
                        .map(|f| f.cam_to_world),
                };
                pose.with_context(|| format!("frame {i} has no pose"))
            })
            .collect()
    }

    /// The road from the LiDAR, not from the trained Gaussians: a plain road's height barely
    /// changes a render, so training leaves its Gaussians free to sink or rise.
    fn road(&self) -> anyhow::Result<Option<RoadGrid>> {
        let Data::Kitti(d) = &self.data else {
            return Ok(None);
        };
        let b = bar("road");
        let progress = |stage: &str, pos: u64, len: u64| b.report(stage, pos, len);
        let road = kitti360_road(d, &self.used, &self.cloud, &progress)?;
        b.finish();
        Ok(Some(road))
    }
}

/// `--road-only`: the road's height grid from the drive's LiDAR, added to the map already
/// at `--out`, its Gaussians left as they are.
fn road_only(a: &Args, drive: &Drive, signing_key: Option<&SigningKey>) -> anyhow::Result<()> {
    anyhow::ensure!(
        matches!(drive.data, Data::Kitti(_)),
        "--road-only: an RGB-D map has no road (the camera is not on a car)"
    );
    let map = TileSet::open(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
    same_drive(
        &map.manifest.source,
        &drive.source.sequence,
        &drive.camera(),
    )
    .with_context(|| format!("--out {}", a.out.display()))?;
    drop(map);
    let Some(road) = drive.road()? else {
        unreachable!("a KITTI-360 drive has a road")
    };
    // The road goes into a staged copy of the set, put in place in one rename. A signature
    // over the old files no longer holds: signed again, or removed.
    let staged = Staged::copy_of(&a.out)?;
    write_road(staged.path(), &road)?;
    let old_signature = staged.path().join(signature::SIGNATURE_FILE);
    match signing_key {
        Some(key) => signature::sign(staged.path(), key).map_err(anyhow::Error::msg)?,
        None if old_signature.exists() => {
            std::fs::remove_file(&old_signature)?;
            eprintln!(
                "warning: the road changes {}: its signature was removed (sign it again with --sign)",
                a.out.display()
            );
        }
        None => {}
    }
    staged.commit()?;
    println!("{}", road_summary(&a.out, &road));
    Ok(())
}

/// The Gaussians every stretch starts from, and the seconds their cloud and their
/// initialisation took.
struct Start {
    gaussians: Vec<Gaussian>,
    cloud_s: f64,
    init_s: f64,
}

/// The drive's coloured point cloud made Gaussians, or a baked map's (`--from-map`).
fn initial_gaussians(a: &Args, drive: &Drive) -> anyhow::Result<Start> {
    let t0 = Instant::now();
    if let Some(dir) = &a.from_map {
        let map = TileSet::open(dir).with_context(|| format!("--from-map {}", dir.display()))?;
        same_drive(
            &map.manifest.source,
            &drive.source.sequence,
            &drive.camera(),
        )
        .with_context(|| format!("--from-map {}", dir.display()))?;
        let gaussians = map.read_all()?;
        return Ok(Start {
            gaussians,
            cloud_s: 0.0,
            init_s: t0.elapsed().as_secs_f64(),
        });
    }
    let b = bar("point cloud");
    let progress = |stage: &str, pos: u64, len: u64| b.report(stage, pos, len);
    let (used, cfg) = (&drive.used, &drive.cloud);
    let cloud = match &drive.data {
        Data::Kitti(d) => kitti360_cloud(d, used, used, cfg, &progress)?,
        Data::Rgbd(d) => rgbd_cloud(d, used, used, cfg, &progress)?,
    };
    b.finish();
    let cloud_s = t0.elapsed().as_secs_f64();
    anyhow::ensure!(!cloud.is_empty(), "no point of the drive could be coloured");
    let t1 = Instant::now();
    let init = InitConfig {
        opacity: a.init_opacity,
        flatness: a.init_flatness,
    };
    let gaussians = gaussians_from_points(&cloud, &init);
    Ok(Start {
        gaussians,
        cloud_s,
        init_s: t1.elapsed().as_secs_f64(),
    })
}

/// The first pass's training configuration and the second's (without densification, with
/// the means' final rate).
fn train_configs(a: &Args) -> (train::TrainConfig, train::TrainConfig) {
    let cfg = train::TrainConfig {
        iterations: a.iterations,
        lambda: a.lambda,
        w_photo: a.w_photo,
        w_reproj: a.w_reproj,
        w_depth: a.w_depth,
        densify: DensifyConfig {
            start: a.densify_from,
            stop: a.densify_until,
            every: a.densify_every,
            grad_threshold: a.grad_threshold,
            reset_every: a.opacity_reset_every,
            ..DensifyConfig::default()
        },
        adam: AdamConfig {
            lr_mean: a.lr_mean,
            lr_scale: a.lr_scale,
            lr_rotation: a.lr_rotation,
            lr_colour: a.lr_colour,
            lr_opacity: a.lr_opacity,
            ..AdamConfig::default()
        },
        mean_lr_final: 0.01,
        growth: a.growth,
        seed: a.seed,
    };
    let fine = train::TrainConfig {
        iterations: a.fine_iterations,
        densify: DensifyConfig {
            start: u32::MAX,
            reset_every: 0,
            ..cfg.densify.clone()
        },
        adam: AdamConfig {
            lr_mean: cfg.adam.lr_mean * cfg.mean_lr_final,
            lr_scale: a.fine_lr_scale.unwrap_or(cfg.adam.lr_scale),
            ..cfg.adam
        },
        mean_lr_final: 1.0,
        ..cfg.clone()
    };
    (cfg, fine)
}

/// One stretch trained: the Gaussians it owns and each pass's report.
pub struct Trained {
    pub stretch: usize,
    pub gaussians: Vec<Gaussian>,
    pub coarse: Option<train::SubmapReport>,
    pub fine: Option<train::SubmapReport>,
}

/// The size factors of the two passes (training renders at 1/n of the camera's size).
fn factors(a: &Args) -> (u32, u32) {
    (a.train_downsample.max(1), a.fine_downsample.max(1))
}

/// Each stretch's two passes. Every stretch starts from `initial` and needs nothing of
/// another, so the result is the same whether one process trains them all or each is a
/// job of its own (the second pass starts from the stretch's own first pass).
fn train_stretches(
    gpu: &Gpu,
    a: &Args,
    drive: &Drive,
    initial: &[Gaussian],
    index: &DriveIndex,
    stretches: &[train::Stretch],
) -> anyhow::Result<Vec<Trained>> {
    let (cfg, fine_cfg) = train_configs(a);
    let (coarse_f, fine_f) = factors(a);
    let cam_full = drive.camera();
    let arcs = index.arcs_of(initial);
    let mut windows: Vec<_> = stretches
        .iter()
        .map(|st| st.window(initial, &arcs, a.overlap))
        .collect();
    let mut reports: Vec<[Option<train::SubmapReport>; 2]> = vec![[None, None]; stretches.len()];
    // One exposure per training frame, learned in the first pass and refined in the second;
    // a frame belongs to one stretch.
    let mut exposures = vec![Exposure::default(); drive.used.len()];
    for (pass, (cfg, f)) in [(&cfg, coarse_f), (&fine_cfg, fine_f)]
        .into_iter()
        .enumerate()
    {
        if cfg.iterations == 0 {
            continue;
        }
        let cam = cam_full.box_filtered(f);
        let frames = load_training_frames(drive, &cam, f, a.w_depth > 0.0)?;
        let b = bar(if pass == 0 {
            "training"
        } else {
            "training at the fine size"
        });
        for ((st, w), r) in stretches.iter().zip(&mut windows).zip(&mut reports) {
            b.set_stage(
                &format!("training {}/{}", st.index + 1, stretches.len()),
                cfg.iterations as u64,
            );
            let window = std::mem::take(w);
            let (g, owner, report) =
                train::train_stretch(gpu, window, st, &frames, &mut exposures, &cam, cfg, &b)?;
            *w = (g, owner);
            r[pass] = Some(report);
        }
        b.finish();
    }
    Ok(stretches
        .iter()
        .zip(windows)
        .zip(reports)
        .map(|((st, (g, owner)), [coarse, fine])| Trained {
            stretch: st.index,
            gaussians: train::owned(&g, &owner),
            coarse,
            fine,
        })
        .collect())
}

/// The stretches' Gaussians as one tile set at `out` (with the road, signed where asked,
/// put in place in one rename), then the held-out frames rendered and scored.
fn write_map(
    gpu: &Gpu,
    a: &Args,
    out: &std::path::Path,
    drive: &Drive,
    jobs: &[Trained],
    [t_cloud, t_init]: [f64; 2],
    signing_key: Option<&SigningKey>,
) -> anyhow::Result<()> {
    let cam_full = drive.camera();
    let source = Source {
        camera: Some(cam_full),
        background: sky_colour(&drive.data, &drive.used)?,
        ..drive.source.clone()
    };
    let road = drive.road()?;
    let gaussians: Vec<Gaussian> = jobs
        .iter()
        .flat_map(|j| j.gaussians.iter().copied())
        .collect();
    let t2 = Instant::now();
    // The whole set (tiles, road, signature) is written beside `out` and put in place in one
    // rename: a bake killed or out of disk leaves the old map as it was.
    eprintln!("writing the tile set {}", out.display());
    let staged = stage_tileset(out, &gaussians, 1.0, source)?;
    if let Some(road) = &road {
        write_road(staged.path(), road)?;
    }
    if let Some(key) = signing_key {
        signature::sign(staged.path(), key).map_err(anyhow::Error::msg)?;
    }
    let manifest = staged.commit()?;
    if let Some(p) = &a.ply {
        ply::write_ply(p, &gaussians)?;
    }
    let t_write = t2.elapsed().as_secs_f64();
    let t3 = Instant::now();
    let eval = score_held_out(gpu, a, drive, &gaussians)?;
    let t_eval = t3.elapsed().as_secs_f64();
    let times = [t_cloud, t_init, t_write, t_eval];
    print_summary(a, out, drive, jobs, &manifest, road.as_ref(), eval, times);
    Ok(())
}

/// The held-out frames rendered from the map and scored against the real ones.
fn score_held_out(
    gpu: &Gpu,
    a: &Args,
    drive: &Drive,
    gaussians: &[Gaussian],
) -> anyhow::Result<Eval> {
    let cam_full = drive.camera();
    let mut r = Renderer::new(gpu, gaussians, &cam_full)?;
    // The held-out frames are also scored at the size of the last training pass.
    let train_factor = train_factor(a);
    let cam_train = cam_full.box_filtered(train_factor);
    let mut eval = Eval {
        psnr: Vec::new(),
        psnr_exposed: Vec::new(),
        psnr_train_size: Vec::new(),
        depth: Vec::new(),
    };
    let bar_eval = bar("held-out frames");
    bar_eval.set_length(drive.held.len() as u64);
    match &drive.data {
        Data::Kitti(d) => {
            let cam = d.camera();
            let velo_to_cam = d.calibration.velo_to_cam();
            for &f in &drive.held {
                let frame = d.frame(f).context("held-out frame")?;
                let img = r.render(&cam, &frame.cam_to_world)?;
                let real = d.load_image(f)?;
                if let Some(dir) = &a.renders {
                    std::fs::create_dir_all(dir)?;
                    write_comparison(&dir.join(format!("{f:06}.png")), &real, &img.colour)?;
                }
                let sky = d.load_semantic(f)?;
                // The map leaves out what moves, so the score does too.
                let keep = |k: usize| {
                    sky.as_ref()
                        .is_none_or(|s| s.data[k] != labels::SKY && !labels::is_movable(s.data[k]))
                };
                eval.psnr.extend(psnr(&img.colour, &real, keep));
                let exposed = with_fitted_exposure(&img.colour, &real, keep);
                eval.psnr_exposed.extend(psnr(&exposed, &real, keep));
                eval.add_train_size(
                    &mut r,
                    &cam_train,
                    &frame.cam_to_world,
                    &real,
                    &keep,
                    train_factor,
                )?;
                let measured: Vec<(usize, f32)> = scan_pixels(d, f, &velo_to_cam)?
                    .into_iter()
                    .map(|(x, y, z)| ((y * cam.width + x) as usize, z))
                    .collect();
                if std::env::var_os("GSRELOC_DEBUG").is_some() {
                    for (k, z) in measured.iter().step_by(measured.len().max(8) / 8) {
                        eprintln!(
                            "pixel {k}: range sensor {z:.2} m, rendered {:.2} m (alpha {:.2})",
                            img.depth[*k] / img.alpha[*k].max(1e-6),
                            img.alpha[*k]
                        );
                    }
                }
                eval.depth
                    .extend(median_depth_error(&img.depth, &img.alpha, &measured));
                bar_eval.inc(1);
            }
        }
        Data::Rgbd(d) => {
            let cam = d.camera;
            for &f in &drive.held {
                let frame = d
                    .frames
                    .iter()
                    .find(|x| x.index == f)
                    .context("held-out frame")?;
                let img = r.render(&cam, &frame.cam_to_world)?;
                let real = d.load_color(f)?;
                if let Some(dir) = &a.renders {
                    std::fs::create_dir_all(dir)?;
                    write_comparison(&dir.join(format!("{f:06}.png")), &real, &img.colour)?;
                }
                eval.psnr.extend(psnr(&img.colour, &real, |_| true));
                let exposed = with_fitted_exposure(&img.colour, &real, |_| true);
                eval.psnr_exposed.extend(psnr(&exposed, &real, |_| true));
                eval.add_train_size(
                    &mut r,
                    &cam_train,
                    &frame.cam_to_world,
                    &real,
                    &|_| true,
                    train_factor,
                )?;
                let depth = d.load_depth(f)?;
                let measured: Vec<(usize, f32)> = depth
                    .data
                    .iter()
                    .enumerate()
                    .filter(|(_, z)| **z > 0.0)
                    .map(|(k, z)| (k, *z))
                    .collect();
                eval.depth
                    .extend(median_depth_error(&img.depth, &img.alpha, &measured));
                bar_eval.inc(1);
            }
        }
    }
    bar_eval.finish();
    Ok(eval)
}

/// The size of the last training pass (1/n).
fn train_factor(a: &Args) -> u32 {
    let (coarse, fine) = factors(a);
    if a.fine_iterations > 0 {
        fine
    } else {
        coarse
    }
}

/// What the bake made, how long it took and how the held-out frames score.
#[allow(clippy::too_many_arguments)]
fn print_summary(
    a: &Args,
    out: &std::path::Path,
    drive: &Drive,
    jobs: &[Trained],
    manifest: &gsreloc::map::tileset::Manifest,
    road: Option<&RoadGrid>,
    mut eval: Eval,
    [t_cloud, t_init, t_write, t_eval]: [f64; 4],
) {
    let submaps: Vec<train::SubmapReport> = jobs.iter().filter_map(|j| j.coarse.clone()).collect();
    let fine_submaps: Vec<train::SubmapReport> =
        jobs.iter().filter_map(|j| j.fine.clone()).collect();
    let seconds = |r: &[train::SubmapReport]| r.iter().map(|s| s.seconds).sum::<f64>();
    let (t_coarse, t_fine) = (seconds(&submaps), seconds(&fine_submaps));
    let t_train = t_coarse + t_fine;
    let (coarse_factor, fine_factor) = factors(a);
    let train_factor = train_factor(a);
    let bytes = manifest.voxel_file.bytes + manifest.gaussian_file.bytes;
    if let Some(from) = &a.from_map {
        println!("map: {} (from the map {})", out.display(), from.display());
    }
    if a.iterations > 0 {
        println!(
            "map: {} ({} submaps of {} m, {} iterations each at 1/{} size, w1 {}, w2 {}, w3 {})",
            out.display(),
            submaps.len(),
            a.submap_length,
            a.iterations,
            a.train_downsample,
            a.w_photo,
            a.w_reproj,
            a.w_depth
        );
        print_submaps(&submaps);
    }
    if a.fine_iterations > 0 {
        println!(
            "  then {} iterations each at 1/{} size, without densification (w1 {}, w2 {}, w3 {}):",
            a.fine_iterations, fine_factor, a.w_photo, a.w_reproj, a.w_depth
        );
        print_submaps(&fine_submaps);
    }
    if a.iterations == 0 && a.fine_iterations == 0 && a.from_map.is_none() {
        println!(
            "map: {} (untrained: the LiDAR initialisation)",
            out.display()
        );
    }
    println!(
        "  {} Gaussians in {} voxels, {:.1} bytes per Gaussian, {:.1} MiB",
        manifest.gaussians,
        manifest.voxels,
        bytes as f64 / manifest.gaussians as f64,
        bytes as f64 / (1u64 << 20) as f64
    );
    if let Some(road) = &road {
        println!("  {}", road_summary(out, road));
    }
    println!(
        "  frames: {} used, {} held out (every {}th)",
        drive.used.len(),
        drive.held.len(),
        a.holdout
    );
    println!(
        "  time: point cloud {t_cloud:.1} s, initialisation {t_init:.1} s, training {t_train:.1} s ({}), writing {t_write:.1} s, evaluation {t_eval:.1} s",
        training_rates(&[
            (a.iterations as usize * submaps.len(), t_coarse, coarse_factor),
            (
                a.fine_iterations as usize * fine_submaps.len(),
                t_train - t_coarse,
                fine_factor
            ),
        ])
    );
    println!(
        "  held-out frames: PSNR median {:.2} dB (min {:.2}){}; depth median relative error {:.2}%",
        median(&mut eval.psnr.clone()),
        eval.psnr.iter().cloned().fold(f64::INFINITY, f64::min),
        if a.rgbd {
            ""
        } else {
            " over static non-sky pixels"
        },
        100.0 * median(&mut eval.depth)
    );
    println!(
        "  held-out frames with their own exposure fitted (a gain and an offset per channel, what training learns for its images): PSNR median {:.2} dB (min {:.2})",
        median(&mut eval.psnr_exposed.clone()),
        eval.psnr_exposed.iter().cloned().fold(f64::INFINITY, f64::min),
    );
    println!(
        "  held-out frames at the training size (1/{train_factor}, the real image box-filtered): PSNR median {:.2} dB (min {:.2})",
        median(&mut eval.psnr_train_size.clone()),
        eval.psnr_train_size.iter().cloned().fold(f64::INFINITY, f64::min),
    );
}

/// "iterations/s: 0.94 at 1/4, 0.56 at 1/2" over the passes that ran: (iterations,
/// seconds, downsampling) each.
fn training_rates(passes: &[(usize, f64, u32)]) -> String {
    let rates: Vec<String> = passes
        .iter()
        .filter(|p| p.0 > 0)
        .map(|&(n, t, f)| format!("{:.2} at 1/{f}", n as f64 / t.max(1e-9)))
        .collect();
    if rates.is_empty() {
        "no iterations".into()
    } else {
        format!("iterations/s: {}", rates.join(", "))
    }
}

/// A map trained further must be of the drive it is trained on: the same sequence and, where
/// the map records it, the same camera. Another drive's frames would pull every Gaussian
/// towards views of somewhere else.
fn same_drive(map: &Source, sequence: &str, camera: &PinholeCamera) -> anyhow::Result<()> {
    anyhow::ensure!(
        map.sequence == sequence,
        "the map is of sequence {:?}, the dataset's is {sequence:?}",
        map.sequence
    );
    if let Some(c) = &map.camera {
        anyhow::ensure!(
            c == camera,
            "the map's camera {c:?} is not the dataset's {camera:?}"
        );
    }
    Ok(())
}

/// Each submap's training report.
fn print_submaps(reports: &[train::SubmapReport]) {
    for (k, s) in reports.iter().enumerate() {
        println!(
            "  submap {k}: {} frames, {} Gaussians in, {} owned out; cloned {}, split {}, pruned {}, refused {}; loss {:.4}; {:.0} s",
            s.frames, s.gaussians_in, s.gaussians_out, s.densify.cloned, s.densify.split, s.densify.pruned, s.densify.refused, s.final_loss, s.seconds
        );
        let st = s.stage_seconds;
        println!(
            "    seconds in render {:.1}, losses {:.1}, backward {:.1}, statistics {:.1}, Adam {:.1}, densify {:.1}",
            st[0], st[1], st[2], st[3], st[4], st[5]
        );
        let kernels: Vec<String> = s
            .kernel_seconds
            .iter()
            .map(|(l, t)| format!("{l} {t:.1}"))
            .collect();
        println!("    device seconds per kernel: {}", kernels.join(", "));
    }
}

/// The GPU renderer sized for the map.
struct Renderer {
    splat: GpuSplatter,
    _arena: Arena,
}

impl Renderer {
    fn new(gpu: &Gpu, gaussians: &[Gaussian], cam: &PinholeCamera) -> anyhow::Result<Renderer> {
        let caps = SplatCapacities::single_view(gaussians.len(), cam.width, cam.height);
        let arena = Arena::new(gpu, caps.arena(0))?;
        let mut splat = GpuSplatter::new(gpu, &arena, caps)?;
        splat.upload_gaussians(gaussians)?;
        Ok(Renderer {
            splat,
            _arena: arena,
        })
    }

    fn render(
        &mut self,
        cam: &PinholeCamera,
        pose: &CameraToWorld,
    ) -> anyhow::Result<gsreloc::splat::gpu::GpuImage> {
        self.splat.render(cam, &[pose.inverse()])?;
        Ok(self.splat.read_view(0)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_further_pass_refuses_a_map_of_another_drive() {
        let camera = PinholeCamera {
            fx: 552.0,
            fy: 552.0,
            cx: 704.0,
            cy: 188.0,
            width: 1408,
            height: 376,
        };
        let map = Source {
            dataset: "/data/town".into(),
            sequence: "drive_0000".into(),
            frames: "0-349".into(),
            camera: Some(camera),
            background: None,
        };
        assert!(same_drive(&map, "drive_0000", &camera).is_ok());
        let err = same_drive(&map, "drive_0003", &camera)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("drive_0000") && err.contains("drive_0003"),
            "{err}"
        );
        let half = camera.box_filtered(2);
        assert!(same_drive(&map, "drive_0000", &half).is_err());
        // A map that does not record its camera is judged by its sequence alone.
        let older = Source {
            camera: None,
            ..map
        };
        assert!(same_drive(&older, "drive_0000", &half).is_ok());
    }
}
