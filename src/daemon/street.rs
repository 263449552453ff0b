//! A synthetic street of Gaussians and a drive along it, rendered from the map itself: the
//! scene of the daemon's tests and of `gsreloc bench track`. Its frames agree with its map
//! exactly, so what it measures is the loop and the tracker, not map quality, and it needs
//! no dataset (the benchmark runs as it is on a machine with a real GPU).

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};

use crate::geom::kitti360::level_camera;
use crate::geom::{CameraToWorld, PinholeCamera};
use crate::splat::Gaussian;

pub const SKY: [f32; 3] = [0.55, 0.65, 0.85];
/// The drive: 5 m/s down the street, weaving gently.
pub const SPEED: f64 = 5.0;

/// A pinhole camera of `width` x `height` with a 77-degree horizontal field of view.
pub fn camera(width: u32, height: u32) -> PinholeCamera {
    PinholeCamera {
        width,
        height,
        fx: width as f64 * 0.625,
        fy: width as f64 * 0.625,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
    }
}

/// Two walls 8 m apart and the road between them, along +x from -10 m in `columns` slices
/// of 15 cm; every Gaussian a random colour (seeded), so the texture has features.
pub fn gaussians(columns: usize) -> Vec<Gaussian> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let mut out = Vec::new();
    let mut add = |p: [f32; 3], rng: &mut rand_pcg::Pcg64| {
        out.push(Gaussian {
            mean: p,
            log_scale: [0.09f32.ln(); 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [0; 3].map(|_| rng.random_range(0.05..0.95)),
            opacity_logit: 3.0,
        })
    };
    for i in 0..columns {
        let x = -10.0 + i as f32 * 0.15;
        for k in 0..33 {
            let z = k as f32 * 0.15;
            add([x, 4.0, z], &mut rng);
            add([x, -4.0, z], &mut rng);
        }
        if i % 2 == 0 {
            for j in 0..32 {
                add([x, -4.0 + j as f32 * 0.25, 0.0], &mut rng);
            }
        }
    }
    out
}

/// The camera `t` seconds into the drive: a car's, weaving gently across its lane, its view
/// along its path (a car's wheels roll: it does not move sideways in its own frame).
pub fn pose_at(t: f64) -> CameraToWorld {
    let sideways = 0.15 * (0.5 * t).cos();
    level_camera(
        Vector3::new(SPEED * t, 0.3 * (0.5 * t).sin(), 1.5),
        sideways.atan2(SPEED),
    )
}

/// One frame of the drive: its time (seconds from 100 s), true pose and image.
pub type StreetFrame = (f64, CameraToWorld, crate::data::image::RgbImage);

/// Writes the street of `columns` slices as a tile set at `dir` for `cam`.
pub fn write_map(
    dir: &std::path::Path,
    columns: usize,
    cam: PinholeCamera,
) -> Result<(crate::map::TileSet, Vec<Gaussian>), crate::map::TileSetError> {
    let gaussians = gaussians(columns);
    let source = crate::map::tileset::Source {
        camera: Some(cam),
        background: Some(SKY),
        ..Default::default()
    };
    crate::map::tileset::write_tileset(dir, &gaussians, 1.0, source)?;
    Ok((crate::map::TileSet::open(dir)?, gaussians))
}

/// The first `n` frames of the drive at `rate_hz`, rendered from `gaussians`.
pub fn render_drive(
    gpu: &crate::gpu::Gpu,
    gaussians: &[Gaussian],
    cam: PinholeCamera,
    n: usize,
    rate_hz: f64,
) -> crate::gpu::GpuResult<Vec<StreetFrame>> {
    use crate::splat::gpu::{GpuSplatter, SplatCapacities};
    let caps = SplatCapacities::single_view(gaussians.len(), cam.width, cam.height);
    let arena = crate::gpu::Arena::new(gpu, caps.arena(0))?;
    let mut splat = GpuSplatter::new(gpu, &arena, caps)?;
    splat.upload_gaussians(gaussians)?;
    (0..n)
        .map(|i| {
            let t = i as f64 / rate_hz;
            let pose = pose_at(t);
            splat.render(&cam, &[pose.inverse()])?;
            Ok((100.0 + t, pose, splat.read_view(0)?.rgb_over(SKY)))
        })
        .collect()
}
