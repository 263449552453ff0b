//! The Gaussian record (RGB only, 14 f32 = 56 bytes) and its activations.

use rand::{Rng, SeedableRng};

/// One 3D Gaussian as trained and stored. Mirrors `Gaussian` in `shaders-glsl/splat_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Gaussian {
    pub mean: [f32; 3],
    /// Natural log of the three axis scales (metres).
    pub log_scale: [f32; 3],
    /// Rotation quaternion w, x, y, z; not necessarily normalised.
    pub rotation: [f32; 4],
    /// Linear RGB as trained (no spherical harmonics).
    pub colour: [f32; 3],
    /// Logit of the opacity.
    pub opacity_logit: f32,
}

/// Bytes of one [`Gaussian`] record, on the GPU and in the tile files (`splat_types.glsl`
/// mirrors it).
pub const GAUSSIAN_BYTES: u64 = std::mem::size_of::<Gaussian>() as u64;
const _: () = assert!(GAUSSIAN_BYTES == 56);

/// Parameters per Gaussian, in the order of [`Gaussian`]'s fields.
pub const PARAMS: usize = 14;

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl Gaussian {
    /// The parameters as f64 in field order: the CPU reference computes in f64.
    pub fn to_params(&self) -> [f64; PARAMS] {
        let mut p = [0.0; PARAMS];
        for (d, s) in p
            .iter_mut()
            .zip(bytemuck::cast_slice::<Gaussian, f32>(std::slice::from_ref(
                self,
            )))
        {
            *d = *s as f64;
        }
        p
    }

    pub fn from_params(p: &[f64; PARAMS]) -> Gaussian {
        let mut g = Gaussian::zeroed();
        for (d, s) in bytemuck::cast_slice_mut::<Gaussian, f32>(std::slice::from_mut(&mut g))
            .iter_mut()
            .zip(p)
        {
            *d = *s as f32;
        }
        g
    }

    pub fn opacity(&self) -> f32 {
        sigmoid(self.opacity_logit as f64) as f32
    }

    pub fn scale(&self) -> [f32; 3] {
        self.log_scale.map(f32::exp)
    }
}

use bytemuck::Zeroable;

/// A seeded cloud of `n` overlapping Gaussians in front of a camera at the origin looking
/// along +z, within `depth` metres: the test and benchmark scene.
pub fn random_scene(n: usize, depth: (f32, f32), spread: f32, seed: u64) -> Vec<Gaussian> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let z = rng.random_range(depth.0..depth.1);
            Gaussian {
                mean: [
                    rng.random_range(-spread..spread) * z,
                    rng.random_range(-spread..spread) * z * 0.5,
                    z,
                ],
                log_scale: [0; 3].map(|_: i32| rng.random_range(-3.0f32..-1.2)),
                rotation: [0; 4].map(|_: i32| rng.random_range(-1.0f32..1.0)),
                colour: [0; 3].map(|_: i32| rng.random_range(0.05f32..1.0)),
                opacity_logit: rng.random_range(-1.0f32..2.5),
            }
        })
        .collect()
}
