//! `gsreloc demo ...`: the kernels at work on real images.

use std::path::PathBuf;

#[derive(clap::Subcommand, Debug)]
pub enum DemoCommand {
    /// Gaussians from one real RGB-D frame (one per depth pixel), rendered on the GPU from the
    /// frame's pose and from a moved pose, beside the real image; also writes the PLY.
    Splat(SplatDemoArgs),
    /// Finds where a window of the query image lies in a reference image by GPU NCC over a
    /// grid of shifts, checks it against the CPU reference, and writes the score map as a PNG.
    Ncc(NccDemoArgs),
}

#[derive(clap::Args, Debug)]
pub struct NccDemoArgs {
    /// The query image; its central window is the template.
    #[arg(long)]
    pub query: PathBuf,
    /// The image searched (defaults to the query image itself).
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Side of the square window, pixels.
    #[arg(long, default_value_t = 128)]
    pub window: u32,
    /// Largest shift searched in x and y, pixels.
    #[arg(long, default_value_t = 40)]
    pub max_shift: i32,
    /// Grid step of the shifts, pixels.
    #[arg(long, default_value_t = 2)]
    pub step: i32,
    /// The score map, as a PNG.
    #[arg(long, default_value = "out/ncc_demo.png")]
    pub out: PathBuf,
    #[command(flatten)]
    pub arena: super::ArenaArgs,
}

#[derive(clap::Args, Debug)]
pub struct SplatDemoArgs {
    /// A 7-Scenes-layout folder [default: the repository's tests/data/7scenes-chess].
    #[arg(long)]
    pub rgbd: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub frame: u32,
    /// One Gaussian every `stride` pixels.
    #[arg(long, default_value_t = 2)]
    pub stride: u32,
    /// The picture: real image | render at its pose | render 15 cm right, 8 degrees left.
    #[arg(long, default_value = "out/splat_demo.png")]
    pub out: PathBuf,
    /// The Gaussians, as a 3DGS PLY.
    #[arg(long, default_value = "out/splat_demo.ply")]
    pub ply: PathBuf,
}

fn demo_splat(a: &SplatDemoArgs) -> anyhow::Result<()> {
    use gsreloc::data::image::{write_rgb_png, RgbImage};
    use gsreloc::data::rgbd::RgbdDataset;
    use gsreloc::geom::{CameraToWorld, PinholeCamera, Se3};
    use gsreloc::splat::{ply, Gaussian};
    use nalgebra::Vector6;

    let rgbd = a.rgbd.clone().unwrap_or_else(gsreloc::assets::chess_subset);
    let data = RgbdDataset::open(&rgbd, Some(a.frame..=a.frame))?;
    let frame = data
        .frames
        .first()
        .ok_or_else(|| anyhow::anyhow!("{}: no frame {}", rgbd.display(), a.frame))?;
    let colour = data.load_color(frame.index)?;
    let depth = data.load_depth(frame.index)?;
    let cam = data.camera;
    let stride = a.stride.max(1);
    let mut gaussians = Vec::new();
    for y in (0..cam.height).step_by(stride as usize) {
        for x in (0..cam.width).step_by(stride as usize) {
            let k = (y * cam.width + x) as usize;
            let z = depth.data[k] as f64;
            if z <= 0.0 {
                continue;
            }
            let p = frame
                .cam_to_world
                .camera_to_world_point(&cam.unproject(&PinholeCamera::pixel_centre(x, y), z));
            let rgb = &colour.data[3 * k..3 * k + 3];
            let s = (0.6 * stride as f64 * z / cam.fx).ln() as f32;
            gaussians.push(Gaussian {
                mean: [p.x as f32, p.y as f32, p.z as f32],
                log_scale: [s; 3],
                rotation: [1.0, 0.0, 0.0, 0.0],
                colour: [0, 1, 2].map(|c| rgb[c] as f32 / 255.0),
                opacity_logit: 2.0,
            });
        }
    }
    anyhow::ensure!(
        !gaussians.is_empty(),
        "frame {} has no valid depth",
        frame.index
    );
    if let Some(dir) = a.ply.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    ply::write_ply(&a.ply, &gaussians)?;
    let moved = CameraToWorld(frame.cam_to_world.0.compose(&Se3::exp(&Vector6::new(
        0.15,
        0.0,
        0.0,
        0.0,
        -8f64.to_radians(),
        0.0,
    ))));
    let same = super::render::render_images(&gaussians, &cam, &frame.cam_to_world, false)?.colour;
    let other = super::render::render_images(&gaussians, &cam, &moved, false)?.colour;
    let (w, h) = (cam.width, cam.height);
    let mut strip = RgbImage::new(3 * w, h);
    let mut psnr_sum = 0.0;
    let mut n = 0usize;
    for y in 0..h {
        for x in 0..w {
            let k = (y * w + x) as usize;
            let put = |strip: &mut RgbImage, col: u32, rgb: [u8; 3]| {
                let o = 3 * (y * 3 * w + col * w + x) as usize;
                strip.data[o..o + 3].copy_from_slice(&rgb);
            };
            let real = [
                colour.data[3 * k],
                colour.data[3 * k + 1],
                colour.data[3 * k + 2],
            ];
            let to8 = |c: [f32; 3]| c.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
            put(&mut strip, 0, real);
            put(&mut strip, 1, to8(same[k]));
            put(&mut strip, 2, to8(other[k]));
            if depth.data[k] > 0.0 {
                for c in 0..3 {
                    let d = same[k][c] as f64 - real[c] as f64 / 255.0;
                    psnr_sum += d * d;
                    n += 1;
                }
            }
        }
    }
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    write_rgb_png(&a.out, &strip)?;
    let psnr = 10.0 * (1.0 / (psnr_sum / n.max(1) as f64)).log10();
    println!(
        "{} Gaussians from frame {} of {} ({}x{}, stride {stride})",
        gaussians.len(),
        frame.index,
        rgbd.display(),
        w,
        h
    );
    println!("render at the frame's own pose: PSNR {psnr:.1} dB against the real image where depth exists");
    println!("picture: {} (real | rendered at its pose | rendered 15 cm right, turned 8 degrees); map: {}", a.out.display(), a.ply.display());
    Ok(())
}

pub fn run(cmd: &DemoCommand) -> anyhow::Result<()> {
    match cmd {
        DemoCommand::Splat(args) => demo_splat(args),
        DemoCommand::Ncc(args) => imp::demo_ncc(args),
    }
}

#[cfg(not(feature = "opencv"))]
mod imp {
    pub fn demo_ncc(_: &super::NccDemoArgs) -> anyhow::Result<()> {
        anyhow::bail!("`demo ncc` reads images with OpenCV: build with the `opencv` feature")
    }
}

#[cfg(feature = "opencv")]
mod imp {
    use anyhow::Context;
    use gsreloc::loc::ncc::{ncc_cpu, GpuNcc};
    use opencv::core::{Mat, Size, Vector, CV_8U};
    use opencv::prelude::*;
    use opencv::{imgcodecs, imgproc};

    use super::super::open_gpu;
    use super::NccDemoArgs;

    fn read_gray(path: &std::path::Path) -> anyhow::Result<(Vec<f32>, u32, u32)> {
        let name = path.to_string_lossy();
        let img = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)
            .with_context(|| format!("{name}: cannot read the image"))?;
        if img.empty() {
            anyhow::bail!("{name}: not a readable image (missing file or unknown format)");
        }
        let (w, h) = (img.cols() as u32, img.rows() as u32);
        let bytes = img
            .data_bytes()
            .with_context(|| format!("{name}: image is not contiguous"))?;
        Ok((bytes.iter().map(|&b| b as f32 / 255.0).collect(), w, h))
    }

    fn window(img: &[f32], width: u32, x0: u32, y0: u32, side: u32, out: &mut Vec<f32>) {
        for y in y0..y0 + side {
            let row = (y * width) as usize;
            out.extend_from_slice(&img[row + x0 as usize..row + (x0 + side) as usize]);
        }
    }

    pub fn demo_ncc(a: &NccDemoArgs) -> anyhow::Result<()> {
        anyhow::ensure!(
            a.step > 0 && a.max_shift >= 0 && a.window > 0,
            "window, step and max shift must be positive"
        );
        let (query_img, qw, qh) = read_gray(&a.query)?;
        let reference = a.reference.clone().unwrap_or_else(|| a.query.clone());
        let (ref_img, rw, rh) = read_gray(&reference)?;
        let side = a.window;
        let (cx, cy) = (
            (qw.saturating_sub(side) / 2) as i32,
            (qh.saturating_sub(side) / 2) as i32,
        );
        let fits = |x: i32, y: i32, w: u32, h: u32| {
            x >= 0 && y >= 0 && x as u32 + side <= w && y as u32 + side <= h
        };
        anyhow::ensure!(
            fits(cx - a.max_shift, cy - a.max_shift, rw, rh) && fits(cx + a.max_shift, cy + a.max_shift, rw, rh) && fits(cx, cy, qw, qh),
            "a {side}-pixel window shifted by up to {} pixels does not fit the {qw}x{qh} query or the {rw}x{rh} reference",
            a.max_shift
        );
        let mut query = Vec::new();
        window(&query_img, qw, cx as u32, cy as u32, side, &mut query);
        let shifts: Vec<i32> = (-a.max_shift..=a.max_shift)
            .step_by(a.step as usize)
            .collect();
        let grid = shifts.len();
        let mut batch = Vec::with_capacity(grid * grid * query.len());
        for &dy in &shifts {
            for &dx in &shifts {
                window(
                    &ref_img,
                    rw,
                    (cx + dx) as u32,
                    (cy + dy) as u32,
                    side,
                    &mut batch,
                );
            }
        }
        let total = grid * grid;
        let (gpu, arena) = open_gpu(&a.arena)?;
        let capacity = 64u32;
        let mut ncc = GpuNcc::new(&gpu, &arena, side, side, capacity)?;
        let mut scores = vec![0.0f32; total];
        let n = query.len();
        let mut kernel_ms = 0.0;
        for (chunk, out) in batch
            .chunks(capacity as usize * n)
            .zip(scores.chunks_mut(capacity as usize))
        {
            if let Some(t) = ncc.score(&query, chunk, out)? {
                kernel_ms += t.nanoseconds * 1e-6;
            }
        }
        let mut reference_scores = vec![0.0f32; total];
        ncc_cpu(&query, &batch, &mut reference_scores);
        let max_diff = scores
            .iter()
            .zip(&reference_scores)
            .map(|(g, c)| (g - c).abs())
            .fold(0.0f32, f32::max);
        let (best, best_score) =
            scores
                .iter()
                .enumerate()
                .fold((0, f32::MIN), |b, (i, &s)| if s > b.1 { (i, s) } else { b });
        let worst = scores.iter().cloned().fold(f32::MAX, f32::min);
        println!("device: {}", gpu.info().name);
        println!(
            "query {} ({qw}x{qh}), reference {} ({rw}x{rh})",
            a.query.display(),
            reference.display()
        );
        println!(
            "{total} candidate windows of {side}x{side}, shifts -{m}..{m} px step {}",
            a.step,
            m = a.max_shift
        );
        println!(
            "best shift: dx {} dy {} px, NCC {best_score:.4} (worst {worst:.4})",
            shifts[best % grid],
            shifts[best / grid]
        );
        println!("GPU kernel time {kernel_ms:.2} ms; max |GPU - CPU reference| = {max_diff:.2e}");
        super::super::save_pipeline_cache(&gpu);
        write_heatmap(&scores, grid, &a.out)?;
        println!("score map: {}", a.out.display());
        Ok(())
    }

    /// The score grid as a colour-mapped PNG, scaled up so that each shift is a visible cell.
    fn write_heatmap(scores: &[f32], grid: usize, out: &std::path::Path) -> anyhow::Result<()> {
        let (lo, hi) = scores
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &s| (l.min(s), h.max(s)));
        let bytes: Vec<u8> = scores
            .iter()
            .map(|&s| (255.0 * (s - lo) / (hi - lo).max(1e-6)) as u8)
            .collect();
        let small = Mat::new_rows_cols_with_data(grid as i32, grid as i32, &bytes)?.try_clone()?;
        debug_assert_eq!(small.typ(), CV_8U);
        let mut big = Mat::default();
        let cell = (512 / grid.max(1)).max(1) as i32;
        imgproc::resize(
            &small,
            &mut big,
            Size::new(grid as i32 * cell, grid as i32 * cell),
            0.0,
            0.0,
            imgproc::INTER_NEAREST,
        )?;
        let mut colour = Mat::default();
        imgproc::apply_color_map(&big, &mut colour, imgproc::COLORMAP_VIRIDIS)?;
        if let Some(dir) = out.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
        }
        let name = out.to_string_lossy();
        anyhow::ensure!(
            imgcodecs::imwrite(out, &colour, &Vector::new())?,
            "{name}: OpenCV could not write the PNG"
        );
        Ok(())
    }
}
