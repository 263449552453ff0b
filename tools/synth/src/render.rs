//! The independent CPU ray caster: camera images with shading and shadows, semantic labels,
//! and the LiDAR. It shares nothing with the splatting code, so maps built from its images are
//! tested against images they did not produce.

use glam::{DMat3, DVec3};
use gsreloc::data::image::{GrayImage, RgbImage};
use gsreloc::data::kitti360::labels;
use gsreloc::geom::{CameraToWorld, PinholeCamera, Se3};
use rand::{Rng, SeedableRng};

use crate::drive::{to_glam, xy, Lighting};
use crate::scene::{Hit, Object, Scene};
use crate::town::{ground_albedo, object_albedo, Route};

/// The static town and its street layout.
pub struct World {
    pub scene: Scene,
    pub route: Route,
}

/// What a ray sees: distance, label and linear albedo (no lighting).
pub struct Sample {
    pub hit: Option<Hit>,
    pub label: u8,
    pub albedo: DVec3,
}

impl World {
    /// Traces a unit ray; `pixel_angle` sets the texture footprint (0 for the LiDAR).
    pub fn sample(&self, o: DVec3, d: DVec3, movers: &[Object], pixel_angle: f64) -> Sample {
        match self.scene.trace(o, d, 1e-6, 1e4, movers, false) {
            None => Sample {
                hit: None,
                label: labels::SKY,
                albedo: DVec3::ZERO,
            },
            Some(hit) => {
                let footprint = hit.t * pixel_angle / hit.normal.dot(d).abs().max(0.15);
                let (albedo, label) = match hit.object {
                    None => ground_albedo(&self.route, xy(hit.point), footprint),
                    Some(i) => {
                        let obj = self.scene.object(i, movers);
                        (
                            object_albedo(
                                obj.material,
                                &obj.shape,
                                hit.point,
                                hit.normal,
                                footprint,
                            ),
                            obj.label,
                        )
                    }
                };
                Sample {
                    hit: Some(hit),
                    label,
                    albedo,
                }
            }
        }
    }

    /// Distance along the unit ray to the first surface, if any.
    pub fn ray_distance(&self, o: DVec3, d: DVec3, movers: &[Object]) -> Option<f64> {
        self.scene
            .trace(o, d, 1e-6, 1e4, movers, false)
            .map(|h| h.t)
    }
}

fn sky(d: DVec3, light: &Lighting) -> DVec3 {
    let up = d.z.max(0.0);
    let horizon = DVec3::new(0.85, 0.88, 0.92);
    let zenith = light.sky_colour * 0.9;
    let base = horizon + (zenith - horizon) * up.powf(0.6);
    let glow = d.dot(light.sun).max(0.0).powi(64) * 2.0;
    base + light.sun_colour * glow * 0.3
}

fn encode(c: DVec3, light: &Lighting) -> [u8; 3] {
    let c = c * light.exposure * light.white_balance;
    let f = |v: f64| (255.0 * v.clamp(0.0, 1.0).powf(1.0 / 2.2) + 0.5) as u8;
    [f(c.x), f(c.y), f(c.z)]
}

/// Renders the colour image and the semantic label image of camera `t_wc`.
pub fn render_camera(
    world: &World,
    cam: &PinholeCamera,
    t_wc: &CameraToWorld,
    light: &Lighting,
    movers: &[Object],
    noise_seed: u64,
) -> (RgbImage, GrayImage) {
    let (r, o) = to_glam(&t_wc.0);
    let mut rgb = RgbImage::new(cam.width, cam.height);
    let mut lab = GrayImage::new(cam.width, cam.height);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(noise_seed);
    let pixel_angle = 1.0 / cam.fx;
    for j in 0..cam.height {
        for i in 0..cam.width {
            let (u, v) = (i as f64 + 0.5, j as f64 + 0.5);
            let d_cam = DVec3::new((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0);
            let d = (r * d_cam).normalize();
            let s = world.sample(o, d, movers, pixel_angle);
            let colour = match s.hit {
                None => sky(d, light),
                Some(hit) => {
                    let n = hit.normal;
                    let ambient = light.sky_colour * (0.55 + 0.45 * n.z) * 0.55;
                    let lambert = n.dot(light.sun).max(0.0);
                    let lit = if lambert > 0.0 {
                        let start = hit.point + n * 1e-4;
                        if world
                            .scene
                            .trace(start, light.sun, 1e-5, 500.0, movers, true)
                            .is_none()
                        {
                            lambert
                        } else {
                            0.0
                        }
                    } else {
                        0.0
                    };
                    s.albedo * (ambient + light.sun_colour * lit * 0.5)
                }
            };
            let noise: f64 = rng.random_range(-0.006..0.006);
            let px = encode(colour + DVec3::splat(noise), light);
            let k = (j * cam.width + i) as usize;
            rgb.data[3 * k..3 * k + 3].copy_from_slice(&px);
            lab.data[k] = s.label;
        }
    }
    (rgb, lab)
}

/// An HDL-64E-like spinning LiDAR.
#[derive(Debug, Clone, Copy)]
pub struct LidarModel {
    pub beams: u32,
    pub elevation_top_deg: f64,
    pub elevation_bottom_deg: f64,
    pub azimuth_step_deg: f64,
    pub max_range: f64,
    /// Range noise: Gaussian of this sigma, clipped to `noise_clip` (the HDL-64E's spec is an
    /// accuracy better than 2 cm).
    pub noise_sigma: f64,
    pub noise_clip: f64,
}

impl LidarModel {
    pub fn hdl64(azimuth_step_deg: f64) -> Self {
        LidarModel {
            beams: 64,
            elevation_top_deg: 2.0,
            elevation_bottom_deg: -24.9,
            azimuth_step_deg,
            max_range: 120.0,
            noise_sigma: 0.006,
            noise_clip: 0.018,
        }
    }
}

/// One revolution: points `[x, y, z, reflectance]` in the LiDAR frame (x forward, y left, z up).
pub fn scan(
    world: &World,
    velo_to_world: &Se3,
    model: &LidarModel,
    movers: &[Object],
    seed: u64,
) -> Vec<[f32; 4]> {
    let (r, o): (DMat3, DVec3) = to_glam(velo_to_world);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let steps = (360.0 / model.azimuth_step_deg).round() as u32;
    let mut points = Vec::with_capacity((steps * model.beams / 2) as usize);
    for b in 0..model.beams {
        let t = b as f64 / (model.beams - 1).max(1) as f64;
        let el = (model.elevation_top_deg
            + (model.elevation_bottom_deg - model.elevation_top_deg) * t)
            .to_radians();
        for a in 0..steps {
            let az = (a as f64 * model.azimuth_step_deg).to_radians();
            let d_velo = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let d = r * d_velo;
            let s = world.sample(o, d, movers, 0.0);
            let Some(hit) = s.hit else { continue };
            if hit.t > model.max_range {
                continue;
            }
            // Box-Muller, clipped.
            let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
            let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            let range = hit.t + (g * model.noise_sigma).clamp(-model.noise_clip, model.noise_clip);
            let p = d_velo * range;
            let reflectance = (0.2126 * s.albedo.x + 0.7152 * s.albedo.y + 0.0722 * s.albedo.z)
                .clamp(0.0, 1.0)
                * 2.0;
            points.push([
                p.x as f32,
                p.y as f32,
                p.z as f32,
                reflectance.min(1.0) as f32,
            ]);
        }
    }
    points
}
