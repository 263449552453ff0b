//! Culling whole blocks of Gaussians on the host before the projection: the GPU projects
//! only the blocks of [`BLOCK`] consecutive Gaussians some of which could reach the image.
//! A submap is gathered voxel by voxel, so a block is a few neighbouring voxels; on a street
//! most of a 150 m submap lies behind or beside the camera (87% of revisit frame 1120's
//! Gaussians), and projecting them was the largest part of a render after the raster.
//!
//! The test is conservative: a block is dropped only where the projection
//! (`project_gaussian` in splat_math.glsl) would give every Gaussian in it no tile. So the
//! image is the same as with every block projected.

use nalgebra::Vector3;

use super::cpu::{JACOBIAN_FOV_LIMIT, NEAR, TILE};
use super::gaussian::Gaussian;
use crate::geom::{PinholeCamera, WorldToCamera};

/// Gaussians a block holds: the projection's workgroup (`splat_project.comp`).
pub const BLOCK: u32 = 256;

/// How far the projection's tile box reaches past a Gaussian's mean, in its own scale:
/// the box spans `ceil(s sqrt(a))` pixels with `s = sqrt(2 ln(255 o)) <= 3.33` sigmas, and
/// `a <= |J_row|^2 sigma_max^2 + dilation`. Rounded up.
const SIGMAS: f64 = 3.34;
/// The box's reach that does not scale with the Gaussian: the dilation's `s sqrt(0.3)`
/// (1.83 px) and the ceiling (1 px), in pixels, rounded up.
const PIXEL_SLACK: f64 = 3.0;

/// A block's bounding sphere of its means and its largest Gaussian's scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockBound {
    pub centre: Vector3<f64>,
    /// The farthest mean from `centre` (metres).
    pub reach: f64,
    /// The largest axis scale of its Gaussians (metres).
    pub sigma_max: f64,
}

/// The bounds of each block of [`BLOCK`] Gaussians, in order.
pub fn block_bounds(gaussians: &[Gaussian]) -> Vec<BlockBound> {
    gaussians
        .chunks(BLOCK as usize)
        .map(|block| {
            let mean = |g: &Gaussian| Vector3::from(g.mean.map(f64::from));
            let (lo, hi) = block.iter().fold(
                (
                    Vector3::repeat(f64::INFINITY),
                    Vector3::repeat(f64::NEG_INFINITY),
                ),
                |(lo, hi), g| (lo.inf(&mean(g)), hi.sup(&mean(g))),
            );
            let centre = (lo + hi) / 2.0;
            let reach = block
                .iter()
                .map(|g| (mean(g) - centre).norm())
                .fold(0.0, f64::max);
            let sigma_max = block
                .iter()
                .flat_map(|g| g.log_scale)
                .map(|s| f64::from(s).exp())
                .fold(0.0, f64::max);
            BlockBound {
                centre,
                reach,
                sigma_max,
            }
        })
        .collect()
}

/// The blocks (indices into `bounds`) that may reach the image of `cam` at `pose`, whose
/// tile grid is `tiles` (x, y).
pub fn visible_blocks(
    bounds: &[BlockBound],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
    tiles: (u32, u32),
) -> Vec<u32> {
    let (wt, ht) = (f64::from(tiles.0 * TILE), f64::from(tiles.1 * TILE));
    let lim_x = JACOBIAN_FOV_LIMIT * 0.5 * f64::from(cam.width) / cam.fx;
    let lim_y = JACOBIAN_FOV_LIMIT * 0.5 * f64::from(cam.height) / cam.fy;
    // A mean can have a tile only on the inner side of four planes through the camera,
    // each pushed out by the box's reach: x >= -z (cx + slack) / fx - rho, and so on.
    let planes = [
        (
            Vector3::new(1.0, 0.0, (cam.cx + PIXEL_SLACK) / cam.fx),
            lim_x,
        ),
        (
            Vector3::new(-1.0, 0.0, (wt + PIXEL_SLACK - cam.cx) / cam.fx),
            lim_x,
        ),
        (
            Vector3::new(0.0, 1.0, (cam.cy + PIXEL_SLACK) / cam.fy),
            lim_y,
        ),
        (
            Vector3::new(0.0, -1.0, (ht + PIXEL_SLACK - cam.cy) / cam.fy),
            lim_y,
        ),
    ];
    (0..bounds.len() as u32)
        .filter(|&i| {
            let b = &bounds[i as usize];
            let c = pose.0.transform_point(&b.centre);
            // The projection culls a Gaussian whose mean is nearer than NEAR.
            if c.z + b.reach < NEAR {
                return false;
            }
            planes.iter().all(|(n, lim)| {
                // |J_row| <= (f / z) sqrt(1 + lim^2): the box's reach in metres at the
                // mean's depth is at most rho (the plane's unit normal shortens it).
                let rho = SIGMAS * (1.0 + lim * lim).sqrt() * b.sigma_max;
                n.dot(&c) / n.norm() + b.reach + rho >= 0.0
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Se3;

    fn gaussian_at(x: f32, y: f32, z: f32, log_scale: f32) -> Gaussian {
        Gaussian {
            mean: [x, y, z],
            log_scale: [log_scale; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [0.5; 3],
            opacity_logit: 3.0,
        }
    }

    #[test]
    fn blocks_behind_or_beside_the_camera_are_dropped_and_those_reaching_in_kept() {
        let cam = PinholeCamera {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
        };
        let block = |x: f32, z: f32, log_scale: f32| {
            (0..BLOCK).map(move |i| gaussian_at(x + 0.001 * i as f32, 0.0, z, log_scale))
        };
        let scene: Vec<Gaussian> = block(0.0, 5.0, -3.0) // ahead
            .chain(block(0.0, -5.0, -3.0)) // behind
            .chain(block(-20.0, 5.0, -3.0)) // far to the left
            .chain(block(-4.0, 5.0, 0.0)) // to the left, 1 m across: reaches in
            .collect();
        let bounds = block_bounds(&scene);
        assert_eq!(bounds.len(), 4);
        assert!((bounds[0].sigma_max - (-3.0f64).exp()).abs() < 1e-9);
        assert!((bounds[0].reach - 0.001 * 255.0 / 2.0).abs() < 1e-4);
        let pose = WorldToCamera(Se3::identity());
        assert_eq!(visible_blocks(&bounds, &cam, &pose, (8, 6)), vec![0, 3]);
        // Turned half round, the camera sees the block that was behind.
        let back = WorldToCamera(Se3::from_rt(
            *nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI)
                .matrix(),
            Vector3::zeros(),
        ));
        assert_eq!(visible_blocks(&bounds, &cam, &back, (8, 6)), vec![1]);
    }
}
