//! `gsreloc bench ...`: GPU kernels against their CPU reference, in one run, as ratios.

use std::time::Instant;

use gsreloc::loc::ncc::{
    ncc_cpu, ncc_shifted, search_image, structured_images, GpuNcc, ShiftedNcc,
};

use gsreloc::features::matching::{nearest_cpu, GpuMatcher};
use gsreloc::features::{Features, Keypoint};

use super::{open_gpu, ArenaArgs};

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// NCC of one query against a batch of candidates: candidates per second, GPU and CPU.
    Ncc(NccBenchArgs),
    /// Gaussian splatting forward and forward+backward, GPU kernels and CPU reference.
    Render(RenderBenchArgs),
    /// Opening a tile set, the memory it holds and a submap's gather; with
    /// `--synthetic-km`, the same for a city made of its copies.
    Map(super::bench_tiles::MapBenchArgs),
    /// The pose search: candidates rendered at reduced size and scored by NCC, per second,
    /// GPU kernels against the CPU reference.
    Search(SearchBenchArgs),
    /// Mutual-nearest-neighbour descriptor matching (the live path's match): GPU kernel and
    /// CPU reference.
    Match(MatchBenchArgs),
    /// The tracking daemon's frame loop: latency percentiles, drops and deadline misses.
    Track(super::bench_track::TrackBenchArgs),
}

#[derive(clap::Args, Debug)]
pub struct SearchBenchArgs {
    /// The tile set (it records its camera).
    #[arg(long)]
    pub map: std::path::PathBuf,
    /// Candidates scored on the GPU (the CPU reference scores `--cpu-candidates`).
    #[arg(long, default_value_t = 32)]
    pub candidates: u32,
    #[arg(long, default_value_t = 4)]
    pub cpu_candidates: u32,
    /// Candidates rendered per batch.
    #[arg(long, default_value_t = 4)]
    pub batch: u32,
    /// Renders at 1/n of the camera's size.
    #[arg(long, default_value_t = 8)]
    pub downsample: u32,
    #[arg(long, default_value_t = 150.0)]
    pub radius: f64,
}

/// Candidates around the map's middle: a level camera 1.6 m above its lowest points nearby,
/// turned in steps of 10 degrees and moved in 2 m steps.
fn search_candidates(
    set: &gsreloc::map::TileSet,
    n: u32,
) -> anyhow::Result<Vec<gsreloc::geom::CameraToWorld>> {
    let m = &set.manifest;
    let (x, y) = (
        (m.bounds_min[0] + m.bounds_max[0]) / 2.0,
        (m.bounds_min[1] + m.bounds_max[1]) / 2.0,
    );
    let mut z: Vec<f32> = Vec::new();
    for (i, _) in set.within(x, y, 10.0)? {
        z.extend(set.gaussians_of(i)?.iter().map(|g| g.mean[2]));
    }
    z.sort_by(f32::total_cmp);
    let ground = z.get(z.len() / 20).copied().unwrap_or(0.0) as f64;
    let base =
        gsreloc::geom::kitti360::level_camera(nalgebra::Vector3::new(x, y, ground + 1.6), 0.0);
    Ok((0..n)
        .map(|k| {
            gsreloc::geom::kitti360::perturb(
                &base,
                2.0 * (k / 36) as f64,
                0.0,
                (10.0 * (k % 36) as f64).to_radians(),
            )
        })
        .collect())
}

fn bench_search(a: &SearchBenchArgs) -> anyhow::Result<()> {
    use gsreloc::map::{submap, TileSet};
    use gsreloc::splat::cpu;
    use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
    let set = TileSet::open(&a.map)?;
    let cam = set.camera()?;
    let f = a.downsample.max(1);
    let small = cam.box_filtered(f);
    let candidates = search_candidates(&set, a.candidates.max(1))?;
    let c = candidates[0].centre();
    let sub = submap::select(&set, c.x, c.y, a.radius, set.manifest.gaussians as usize)?;
    anyhow::ensure!(
        !sub.gaussians.is_empty(),
        "the map is empty around its middle"
    );
    let batch = a.batch.max(1);
    let caps = SplatCapacities {
        max_views: batch,
        ..SplatCapacities::single_view(sub.gaussians.len(), small.width, small.height)
    };
    let px = (small.width * small.height) as usize;
    // Scored as the search scores: local contrast out, at the shifts of half a yaw step.
    let search = gsreloc::loc::search::SearchConfig::default();
    let max_shift = gsreloc::loc::search::yaw_shift_px(&search, &small, false);
    let (w, h, r) = (
        small.width as usize,
        small.height as usize,
        search.local_radius as usize,
    );
    let normalised = |image: Vec<f32>| search_image(image, w, h, r);
    let ncc_bytes = ShiftedNcc::bytes(small.width, small.height, max_shift, batch);
    let base = caps.arena(ncc_bytes);
    let (gpu, arena) = super::open_gpu_with(gsreloc::gpu::ArenaCapacities {
        device_local: base.device_local,
        host_visible: base.host_visible + 2 * ncc_bytes,
    })?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    println!(
        "workload: {} Gaussians within {} m, candidates at {}x{}, batches of {batch}, each \
         scored at {} shifts",
        sub.gaussians.len(),
        a.radius,
        small.width,
        small.height,
        2 * max_shift + 1
    );
    let mut splat = GpuSplatter::new(&gpu, &arena, caps)?;
    splat.upload_gaussians(&sub.gaussians)?;
    let mut ncc = ShiftedNcc::new(&gpu, &arena, small.width, small.height, max_shift, batch)?;
    // The query: the first candidate's own render, so the scores are meaningful.
    splat.render(&small, &[candidates[0].inverse()])?;
    let query = normalised(splat.read_view(0)?.luma_over([0.0; 3]));
    let mut score_all = |splat: &mut GpuSplatter| -> anyhow::Result<(f64, Vec<f32>)> {
        let start = Instant::now();
        let mut scores = Vec::new();
        let mut best = Vec::new();
        for chunk in candidates.chunks(batch as usize) {
            let views: Vec<_> = chunk.iter().map(|p| p.inverse()).collect();
            splat.render(&small, &views)?;
            let mut all = Vec::with_capacity(px * chunk.len());
            for v in 0..chunk.len() as u32 {
                all.extend(normalised(splat.read_view(v)?.luma_over([0.0; 3])));
            }
            ncc.score(&query, &all, &mut best)?;
            scores.extend(best.iter().map(|b| b.0));
        }
        Ok((
            candidates.len() as f64 / start.elapsed().as_secs_f64(),
            scores,
        ))
    };
    let (gpu_rate, gpu_scores) = score_all(&mut splat)?;
    // The same candidates on the search's stand-in for the submap (`splat::lod`).
    let t = Instant::now();
    let stand_in =
        gsreloc::loc::search::stand_in(&sub.gaussians, search.range_xy, &small, [c.x, c.y]);
    let coarsen_s = t.elapsed().as_secs_f64();
    splat.upload_gaussians(&stand_in)?;
    let (lod_rate, lod_scores) = score_all(&mut splat)?;
    println!(
        "stand-in: {} Gaussians of {} ({:.0}%, made in {:.0} ms): {lod_rate:.2} candidates/s \
         against {gpu_rate:.2}, ratio {:.2}; scores correlate at {:.3}, the query's own pose \
         {:.3} against {:.3}, ranked {} of {}",
        stand_in.len(),
        sub.gaussians.len(),
        100.0 * stand_in.len() as f64 / sub.gaussians.len() as f64,
        coarsen_s * 1e3,
        lod_rate / gpu_rate,
        pearson(&gpu_scores, &lod_scores),
        lod_scores[0],
        gpu_scores[0],
        1 + lod_scores.iter().filter(|&&s| s > lod_scores[0]).count(),
        lod_scores.len()
    );
    let n_cpu = (a.cpu_candidates.max(1) as usize).min(candidates.len());
    let start = Instant::now();
    let mut cpu_scores = Vec::with_capacity(n_cpu);
    for p in &candidates[..n_cpu] {
        let r = cpu::render(&sub.gaussians, &small, &p.inverse());
        let luma: Vec<f32> = r
            .colour
            .iter()
            .map(|c| gsreloc::data::image::luma(c.map(|v| v as f32)))
            .collect();
        cpu_scores.push(ncc_shifted(&query, &normalised(luma), w, max_shift as usize).0);
    }
    let cpu_rate = n_cpu as f64 / start.elapsed().as_secs_f64();
    let diff = cpu_scores
        .iter()
        .zip(&gpu_scores)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!(
        "GPU: {} candidates, {gpu_rate:.2} candidates/s (render, read-back, NCC) | CPU reference: {n_cpu} candidates, {cpu_rate:.2} candidates/s | scores agree within {diff:.1e}",
        candidates.len()
    );
    println!(
        "ratio gpu/cpu (candidates per second): {:.2}",
        gpu_rate / cpu_rate
    );
    super::save_pipeline_cache(&gpu);
    Ok(())
}

/// Pearson's correlation of two equally long series.
fn pearson(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt().max(1e-30)
}

#[derive(clap::Args, Debug)]
pub struct RenderBenchArgs {
    /// Scene sizes, comma-separated.
    #[arg(long, default_value = "100000,1000000")]
    pub gaussians: String,
    /// Image sizes WxH, comma-separated.
    #[arg(long, default_value = "704x188,1408x376")]
    pub sizes: String,
    /// Timed GPU repeats per configuration (the CPU reference runs once).
    #[arg(long, default_value_t = 3)]
    pub repeats: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Render this tile set's submap instead of random scenes (with --dataset and --frame):
    /// per kernel, its device time against its bound on this device.
    #[arg(long)]
    pub map: Option<std::path::PathBuf>,
    /// The drive whose frame gives the pose (KITTI-360 layout; 7-Scenes with --rgbd).
    #[arg(long)]
    pub dataset: Option<std::path::PathBuf>,
    #[arg(long)]
    pub rgbd: bool,
    /// The frame whose true pose the map is rendered at.
    #[arg(long)]
    pub frame: Option<u32>,
    /// The submap's radius around the pose, metres (the tracker's).
    #[arg(long, default_value_t = 150.0)]
    pub radius: f64,
}

#[derive(clap::Args, Debug)]
pub struct NccBenchArgs {
    /// Candidates per batch (K).
    #[arg(long, default_value_t = 64)]
    pub candidates: u32,
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    #[arg(long, default_value_t = 128)]
    pub height: u32,
    /// Timed GPU batches.
    #[arg(long, default_value_t = 50)]
    pub repeats: u32,
    /// Timed CPU batches (the reference is slow).
    #[arg(long, default_value_t = 3)]
    pub cpu_repeats: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub arena: ArenaArgs,
}

#[derive(clap::Args, Debug)]
pub struct MatchBenchArgs {
    /// Descriptors in each of the two sets (the tracker's `max_keypoints`).
    #[arg(long, default_value_t = 1024)]
    pub keypoints: u32,
    /// Floats a descriptor (XFeat's 64).
    #[arg(long, default_value_t = 64)]
    pub dim: u32,
    #[arg(long, default_value_t = 10)]
    pub repeats: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub arena: ArenaArgs,
}

pub fn run(cmd: &BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Ncc(args) => bench_ncc(args),
        BenchCommand::Render(args) => bench_render(args),
        BenchCommand::Map(args) => super::bench_tiles::run(args),
        BenchCommand::Search(args) => bench_search(args),
        BenchCommand::Match(args) => bench_match(args),
        BenchCommand::Track(args) => super::bench_track::bench_track(args),
    }
}

fn bench_ncc(a: &NccBenchArgs) -> anyhow::Result<()> {
    let (gpu, arena) = open_gpu(&a.arena)?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    println!(
        "workload: {} candidates of {}x{} per batch",
        a.candidates, a.width, a.height
    );
    let query = structured_images(a.seed, a.width, a.height, 1);
    let batch = structured_images(a.seed + 1, a.width, a.height, a.candidates);
    let k = a.candidates as usize;
    let mut gpu_scores = vec![0.0f32; k];
    let mut cpu_scores = vec![0.0f32; k];

    let mut ncc = GpuNcc::new(&gpu, &arena, a.width, a.height, a.candidates)?;
    // Warm-up: uploads the batch and compiles anything the driver defers.
    ncc.score(&query, &batch, &mut gpu_scores)?;

    let start = Instant::now();
    let mut kernel_ns = 0.0;
    for _ in 0..a.repeats {
        if let Some(t) = ncc.score_resident(a.candidates, &mut gpu_scores)? {
            kernel_ns += t.nanoseconds;
        }
    }
    let gpu_resident_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    for _ in 0..a.repeats {
        ncc.score(&query, &batch, &mut gpu_scores)?;
    }
    let gpu_upload_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    for _ in 0..a.cpu_repeats {
        ncc_cpu(&query, &batch, &mut cpu_scores);
    }
    let cpu_s = start.elapsed().as_secs_f64();

    let max_diff = gpu_scores
        .iter()
        .zip(&cpu_scores)
        .map(|(g, c)| (g - c).abs())
        .fold(0.0f32, f32::max);
    let per_s = |batches: u32, secs: f64| (batches as f64 * k as f64) / secs.max(1e-12);
    let gpu_rate = per_s(a.repeats, gpu_resident_s);
    let cpu_rate = per_s(a.cpu_repeats, cpu_s);
    println!("max |gpu - cpu| score: {max_diff:.2e}");
    if kernel_ns > 0.0 {
        println!(
            "gpu kernel alone (timestamps): {:.0} candidates/s",
            per_s(a.repeats, kernel_ns * 1e-9)
        );
    }
    println!(
        "gpu with upload of query and batch: {:.0} candidates/s",
        per_s(a.repeats, gpu_upload_s)
    );
    println!(
        "gpu kernel on a resident batch (submit and wait included): {gpu_rate:.0} candidates/s"
    );
    println!("cpu reference: {cpu_rate:.0} candidates/s");
    drop(ncc);
    super::save_pipeline_cache(&gpu);
    println!(
        "ratio gpu/cpu (candidates per second): {:.2}",
        gpu_rate / cpu_rate
    );
    Ok(())
}

pub(super) fn parse_list<T: std::str::FromStr>(s: &str, what: &str) -> anyhow::Result<Vec<T>> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<T>()
                .map_err(|_| anyhow::anyhow!("{what}: `{x}` is not valid"))
        })
        .collect()
}

pub(super) fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("--sizes: `{s}` is not WxH"))?;
    Ok((w.trim().parse()?, h.trim().parse()?))
}

fn bench_render(a: &RenderBenchArgs) -> anyhow::Result<()> {
    if let Some(map) = &a.map {
        return super::bench_render_map::run(a, map);
    }
    use gsreloc::geom::{PinholeCamera, WorldToCamera};
    use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
    use gsreloc::splat::{cpu, random_scene};
    use rand::{Rng, SeedableRng};

    let counts: Vec<u32> = parse_list(&a.gaussians, "--gaussians")?;
    let sizes: Vec<(u32, u32)> = a
        .sizes
        .split(',')
        .map(parse_size)
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(a.repeats > 0, "--repeats must be positive");
    let (max_w, max_h) = sizes
        .iter()
        .fold((1, 1), |m, s| (m.0.max(s.0), m.1.max(s.1)));
    let (gpu, _) = open_gpu(&super::ArenaArgs {
        device_local_mib: 1,
        host_visible_mib: 1,
    })?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    let (mut gpu_total, mut cpu_total) = (0.0f64, 0.0f64);
    for &n in &counts {
        let scene = random_scene(n as usize, (2.0, 40.0), 0.6, a.seed);
        // One arena and renderer per scene size, for every image size.
        let caps = SplatCapacities::single_view(n as usize, max_w, max_h);
        let arena = gsreloc::gpu::Arena::new(&gpu, caps.arena(0))?;
        let mut splat = GpuSplatter::new(&gpu, &arena, caps)?;
        splat.upload_gaussians(&scene)?;
        for &(w, h) in &sizes {
            // KITTI-360's P_rect_00 scaled to the image width.
            let s = w as f64 / 1408.0;
            let cam = PinholeCamera {
                fx: 552.554 * s,
                fy: 552.554 * s,
                cx: w as f64 * 0.484,
                cy: h as f64 * 0.636,
                width: w,
                height: h,
            };
            let pose = WorldToCamera(gsreloc::geom::Se3::identity());
            let px = (w * h) as usize;
            let mut rng = rand_pcg::Pcg64::seed_from_u64(a.seed);
            let d_colour: Vec<f32> = (0..3 * px).map(|_| rng.random_range(-1.0..1.0)).collect();
            let d_depth: Vec<f32> = (0..px).map(|_| rng.random_range(-0.01..0.01)).collect();
            let d_alpha: Vec<f32> = (0..px).map(|_| rng.random_range(-1.0..1.0)).collect();
            let stats = splat.render(&cam, &[pose])?; // warm-up
            if std::env::var_os("GSRELOC_TIMINGS").is_some() {
                for t in &stats.timings {
                    eprintln!("  {:>18}: {:8.2} ms", t.label, t.nanoseconds * 1e-6);
                }
            }
            let start = Instant::now();
            for _ in 0..a.repeats {
                splat.render(&cam, &[pose])?;
            }
            let gpu_fwd = start.elapsed().as_secs_f64() / a.repeats as f64;
            let start = Instant::now();
            for _ in 0..a.repeats {
                splat.render(&cam, &[pose])?;
                splat.backward(&d_colour, &d_depth, &d_alpha)?;
            }
            let gpu_both = start.elapsed().as_secs_f64() / a.repeats as f64;
            let start = Instant::now();
            let rendered = cpu::render(&scene, &cam, &pose);
            let cpu_fwd = start.elapsed().as_secs_f64();
            let dc: Vec<[f64; 3]> = d_colour
                .chunks_exact(3)
                .map(|c| [c[0] as f64, c[1] as f64, c[2] as f64])
                .collect();
            let dd: Vec<f64> = d_depth.iter().map(|&v| v as f64).collect();
            let da: Vec<f64> = d_alpha.iter().map(|&v| v as f64).collect();
            let start = Instant::now();
            let _ = cpu::render(&scene, &cam, &pose);
            let _ = cpu::backward(&scene, &cam, &pose, &dc, &dd, &da);
            let cpu_both = start.elapsed().as_secs_f64();
            let coverage = rendered.alpha.iter().filter(|&&v| v > 0.5).count() as f64 / px as f64;
            println!(
                "{n} Gaussians at {w}x{h}: {} intersections ({} dropped), {:.0}% covered | GPU forward {:.1} ms, forward+backward {:.1} ms | CPU forward {:.1} ms, forward+backward {:.1} ms | CPU/GPU {:.1}x, {:.1}x",
                stats.intersections, stats.dropped, 100.0 * coverage, 1e3 * gpu_fwd, 1e3 * gpu_both, 1e3 * cpu_fwd, 1e3 * cpu_both, cpu_fwd / gpu_fwd, cpu_both / gpu_both
            );
            gpu_total += gpu_both;
            cpu_total += cpu_both;
        }
    }
    super::save_pipeline_cache(&gpu);
    println!(
        "ratio cpu/gpu (forward+backward, all configurations): {:.2}",
        cpu_total / gpu_total
    );
    Ok(())
}

/// `n` random unit rows of `dim` floats.
fn random_features(rng: &mut impl rand::Rng, n: u32, dim: u32) -> Features {
    let dim = dim as usize;
    let mut descriptors = Vec::with_capacity(n as usize * dim);
    for _ in 0..n {
        let row: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        descriptors.extend(row.iter().map(|x| x / norm));
    }
    let keypoints = (0..n)
        .map(|i| Keypoint {
            x: i as f32,
            y: 0.0,
            score: 1.0,
        })
        .collect();
    Features {
        keypoints,
        dim,
        descriptors,
    }
}

fn bench_match(a: &MatchBenchArgs) -> anyhow::Result<()> {
    use rand::SeedableRng;
    let (gpu, arena) = open_gpu(&a.arena)?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    println!(
        "workload: {} against {} descriptors of {} floats, both directions",
        a.keypoints, a.keypoints, a.dim
    );
    let mut rng = rand_pcg::Pcg64::seed_from_u64(a.seed);
    let fa = random_features(&mut rng, a.keypoints, a.dim);
    let fb = random_features(&mut rng, a.keypoints, a.dim);
    let mut matcher = GpuMatcher::new(&gpu, &arena, a.keypoints, a.dim)?;
    // Warm-up: compiles anything the driver defers.
    let gpu_pairs = matcher.nearest_both(&fa, &fb)?;
    let start = Instant::now();
    let mut kernel_ns = 0.0;
    for _ in 0..a.repeats {
        matcher.nearest_both(&fa, &fb)?;
        kernel_ns += matcher
            .last_timings()
            .iter()
            .map(|t| t.nanoseconds)
            .sum::<f64>();
    }
    let gpu_s = start.elapsed().as_secs_f64() / a.repeats as f64;
    let start = Instant::now();
    let dim = a.dim as usize;
    let cpu_pairs = (
        nearest_cpu(&fa.descriptors, &fb.descriptors, dim),
        nearest_cpu(&fb.descriptors, &fa.descriptors, dim),
    );
    let cpu_s = start.elapsed().as_secs_f64();
    let same = gpu_pairs
        .0
        .iter()
        .zip(&cpu_pairs.0)
        .all(|(g, c)| g.0 == c.0)
        && gpu_pairs
            .1
            .iter()
            .zip(&cpu_pairs.1)
            .all(|(g, c)| g.0 == c.0);
    println!("gpu nearest neighbours equal the cpu reference's: {same}");
    // Both directions score every pair: 2 n^2 dim multiply-adds.
    let fma = 2.0 * (a.keypoints as f64).powi(2) * a.dim as f64;
    let rate = |s: f64| fma / s.max(1e-12) * 1e-9;
    if kernel_ns > 0.0 {
        let k = kernel_ns * 1e-9 / a.repeats as f64;
        println!(
            "gpu kernels alone (timestamps): {:.1} ms, {:.2} G multiply-adds/s",
            k * 1e3,
            rate(k)
        );
    }
    println!(
        "gpu with upload and readback: {:.1} ms, {:.2} G multiply-adds/s",
        gpu_s * 1e3,
        rate(gpu_s)
    );
    println!(
        "cpu reference: {:.1} ms, {:.2} G multiply-adds/s",
        cpu_s * 1e3,
        rate(cpu_s)
    );
    println!("ratio cpu/gpu (time): {:.2}", cpu_s / gpu_s);
    drop(matcher);
    super::save_pipeline_cache(&gpu);
    anyhow::ensure!(same, "the GPU matcher disagrees with the CPU reference");
    Ok(())
}
