//! `gsreloc render`: colour, depth and alpha images of a PLY map from one pose.

use std::path::{Path, PathBuf};

use anyhow::Context;
use gsreloc::data::image::{write_gray_png, write_rgb_png, GrayImage, RgbImage};
use gsreloc::geom::{CameraToWorld, PinholeCamera, Se3};
use gsreloc::splat::gpu::{GpuImage, GpuSplatter, SplatCapacities};
use gsreloc::splat::{cpu, ply, Gaussian};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// The map, as a standard 3DGS PLY.
    #[arg(long)]
    pub ply: PathBuf,
    /// Camera-to-world pose `x,y,z,qx,qy,qz,qw` (TUM order; camera axes x right, y down, z forward).
    #[arg(long, allow_hyphen_values = true)]
    pub pose: String,
    /// Intrinsics `fx,fy,cx,cy,width,height` in OpenCV's convention (pixel centres at integers).
    /// Default: KITTI-360's P_rect_00 at 1408x376, scaled by --scale.
    #[arg(long)]
    pub intrinsics: Option<String>,
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// The colour image; `<stem>_depth.png` (16-bit, millimetres) and `<stem>_alpha.png` go beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Render with the CPU reference instead of the GPU.
    #[arg(long)]
    pub cpu: bool,
}

fn numbers(s: &str, n: usize, what: &str) -> anyhow::Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .with_context(|| format!("{what}: `{x}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    anyhow::ensure!(
        v.len() == n,
        "{what}: expected {n} comma-separated numbers, found {}",
        v.len()
    );
    Ok(v)
}

pub fn parse_pose(s: &str) -> anyhow::Result<CameraToWorld> {
    let v = numbers(s, 7, "--pose x,y,z,qx,qy,qz,qw")?;
    let q = Quaternion::new(v[6], v[3], v[4], v[5]);
    anyhow::ensure!(q.norm() > 1e-9, "--pose: the quaternion is zero");
    Ok(CameraToWorld(Se3(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(q),
    ))))
}

pub fn parse_camera(intrinsics: Option<&str>, scale: f64) -> anyhow::Result<PinholeCamera> {
    anyhow::ensure!(
        scale > 0.0 && scale <= 4.0,
        "--scale {scale}: expected (0, 4]"
    );
    let cam = match intrinsics {
        Some(s) => {
            let v = numbers(s, 6, "--intrinsics fx,fy,cx,cy,width,height")?;
            anyhow::ensure!(
                v[4] >= 1.0 && v[5] >= 1.0,
                "--intrinsics: the image size must be positive"
            );
            let k = nalgebra::Matrix3::new(v[0], 0.0, v[2], 0.0, v[1], v[3], 0.0, 0.0, 1.0);
            PinholeCamera::from_opencv(&k, v[4] as u32, v[5] as u32)
        }
        None => {
            let k = nalgebra::Matrix3::new(
                552.554261, 0.0, 682.049453, 0.0, 552.554261, 238.769549, 0.0, 0.0, 1.0,
            );
            PinholeCamera::from_opencv(&k, 1408, 376)
        }
    };
    Ok(if scale == 1.0 { cam } else { cam.scaled(scale) })
}

/// Renders `gaussians` from `pose`, on the GPU unless `cpu`.
pub fn render_images(
    gaussians: &[Gaussian],
    cam: &PinholeCamera,
    pose: &CameraToWorld,
    on_cpu: bool,
) -> anyhow::Result<GpuImage> {
    let w2c = pose.inverse();
    if on_cpu {
        let r = cpu::render(gaussians, cam, &w2c);
        return Ok(GpuImage {
            width: r.width,
            height: r.height,
            colour: r.colour.iter().map(|c| c.map(|v| v as f32)).collect(),
            depth: r.depth.iter().map(|&v| v as f32).collect(),
            alpha: r.alpha.iter().map(|&v| v as f32).collect(),
        });
    }
    let caps = SplatCapacities::single_view(gaussians.len(), cam.width, cam.height);
    let (gpu, arena) = super::open_gpu_with(caps.arena(0))?;
    let mut splat = GpuSplatter::new(&gpu, &arena, caps)?;
    splat.upload_gaussians(gaussians)?;
    let stats = splat.render(cam, &[w2c])?;
    if stats.dropped > 0 {
        eprintln!(
            "warning: {} intersections beyond {:.1} m dropped to fit the capacity",
            stats.dropped, stats.max_depth
        );
    }
    let img = splat.read_view(0)?;
    super::save_pipeline_cache(&gpu);
    Ok(img)
}

fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "render".into());
    out.with_file_name(format!("{stem}_{suffix}.png"))
}

pub fn run(a: &RenderArgs) -> anyhow::Result<()> {
    let gaussians = ply::read_ply(&a.ply)?;
    anyhow::ensure!(
        !gaussians.is_empty(),
        "{}: the map holds no Gaussians",
        a.ply.display()
    );
    let cam = parse_camera(a.intrinsics.as_deref(), a.scale)?;
    let pose = parse_pose(&a.pose)?;
    let img = render_images(&gaussians, &cam, &pose, a.cpu)?;
    write_outputs(&a.out, &cam, &img.colour, &img.depth, &img.alpha)?;
    println!(
        "rendered {} Gaussians at {}x{}: {}, {}, {}",
        gaussians.len(),
        cam.width,
        cam.height,
        a.out.display(),
        sibling(&a.out, "depth").display(),
        sibling(&a.out, "alpha").display()
    );
    Ok(())
}

/// Colour (clamped to [0, 1]), depth as 16-bit millimetres of the alpha-normalised depth,
/// and alpha as 8-bit.
pub fn write_outputs(
    out: &Path,
    cam: &PinholeCamera,
    colour: &[[f32; 3]],
    depth: &[f32],
    alpha: &[f32],
) -> anyhow::Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
    }
    let mut rgb = RgbImage::new(cam.width, cam.height);
    for (px, c) in rgb.data.chunks_exact_mut(3).zip(colour) {
        for k in 0..3 {
            px[k] = (c[k].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        }
    }
    write_rgb_png(out, &rgb)?;
    let mut a8 = GrayImage::new(cam.width, cam.height);
    for (p, &a) in a8.data.iter_mut().zip(alpha) {
        *p = (a.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    }
    write_gray_png(&sibling(out, "alpha"), &a8)?;
    let mm: Vec<u16> = depth
        .iter()
        .zip(alpha)
        .map(|(&d, &a)| {
            if a > 0.5 {
                ((d / a) * 1000.0).clamp(0.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let path = sibling(out, "depth");
    image::save_buffer(
        &path,
        bytemuck::cast_slice(&mm),
        cam.width,
        cam.height,
        image::ExtendedColorType::L16,
    )
    .with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}
