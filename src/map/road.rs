//! The road's height under the map: a grid on x, y of the height of the lowest surface in
//! each cell. `gsreloc-pack` takes it from the range sensor's returns and stores it with
//! the tiles (`road.bin`); for a map without one the tracker takes it from each submap's
//! Gaussians off the tracking thread. A car's camera rides
//! a calibrated height above the road, so the tracker can hold its height to the road's
//! (what PnP measures worst on a straight street: up and down, where a shift trades
//! against a pitch).

use nalgebra::Vector3;

use super::cloud::{CloudConfig, VoxelAccumulator};
use crate::data::kitti360::Kitti360;
use crate::data::DataResult;
use crate::splat::Gaussian;

/// The grid's cells, metres: a lane's width, so a cell under the camera holds road and
/// seldom the kerb.
pub const CELL_M: f64 = 2.0;

/// Fewer Gaussians than this in a cell: no height there (a stray Gaussian is not a road).
const MIN_PER_CELL: usize = 8;
/// The road is the lowest surface: this quantile of a cell's heights stands in it, above
/// the few strays under it...
const QUANTILE: f64 = 0.1;
/// ...and the road's layer spans this much below and above that (metres): the Gaussians
/// of a LiDAR-initialised road spread a few centimetres, a kerb stands 15 cm proud.
const LAYER_BELOW: f32 = 0.1;
const LAYER_ABOVE: f32 = 0.12;

#[derive(Debug, Clone, Default)]
pub struct RoadGrid {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    /// Row-major (y rows), NaN where the cell has no height.
    z: Vec<f32>,
}

impl RoadGrid {
    /// The grid of `cell` metres over the extent of `gaussians`.
    pub fn from_gaussians(gaussians: &[Gaussian], cell: f64) -> RoadGrid {
        let means: Vec<[f32; 3]> = gaussians.iter().map(|g| g.mean).collect();
        RoadGrid::from_points(&means, cell)
    }

    /// The grid of `cell` metres over the extent of `points` (world x, y, z): from the
    /// range sensor's returns, the road where it was measured, before training moved any
    /// Gaussian (a plain road's height barely changes a render, so nothing holds its
    /// Gaussians up or down).
    pub fn from_points(points: &[[f32; 3]], cell: f64) -> RoadGrid {
        let cell = cell.max(0.1);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
        }
        if !(lo[0].is_finite() && lo[1].is_finite()) {
            return RoadGrid::default();
        }
        let nx = ((hi[0] - lo[0]) / cell).floor() as usize + 1;
        let ny = ((hi[1] - lo[1]) / cell).floor() as usize + 1;
        let mut heights: Vec<Vec<f32>> = vec![Vec::new(); nx * ny];
        for p in points {
            let ix = ((p[0] as f64 - lo[0]) / cell) as usize;
            let iy = ((p[1] as f64 - lo[1]) / cell) as usize;
            heights[iy.min(ny - 1) * nx + ix.min(nx - 1)].push(p[2]);
        }
        let z = heights.into_iter().map(road_height).collect();
        RoadGrid {
            x0: lo[0],
            y0: lo[1],
            cell,
            nx,
            ny,
            z,
        }
    }

    /// A grid read back from a map: `z` row-major (y rows), NaN where no height. `None`
    /// when the sizes disagree or the geometry is not finite and positive.
    pub fn from_parts(
        origin: [f64; 2],
        cell: f64,
        nx: usize,
        ny: usize,
        z: Vec<f32>,
    ) -> Option<RoadGrid> {
        let ok = origin.iter().all(|v| v.is_finite())
            && cell.is_finite()
            && cell > 0.0
            && nx.checked_mul(ny) == Some(z.len());
        ok.then_some(RoadGrid {
            x0: origin[0],
            y0: origin[1],
            cell,
            nx,
            ny,
            z,
        })
    }

    /// Origin, cell, columns, rows and heights: what [`RoadGrid::from_parts`] takes.
    pub fn parts(&self) -> ([f64; 2], f64, usize, usize, &[f32]) {
        ([self.x0, self.y0], self.cell, self.nx, self.ny, &self.z)
    }

    pub fn is_empty(&self) -> bool {
        self.z.iter().all(|z| !z.is_finite())
    }

    /// The road's height at (x, y), if the map has a road there.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let fx = (x - self.x0) / self.cell;
        let fy = (y - self.y0) / self.cell;
        if !(fx >= 0.0 && fy >= 0.0) {
            return None;
        }
        let (ix, iy) = (fx as usize, fy as usize);
        if ix >= self.nx || iy >= self.ny {
            return None;
        }
        let z = self.z[iy * self.nx + ix];
        z.is_finite().then_some(z as f64)
    }
}

/// The road under KITTI-360 frames `frames` (every `cfg.scan_stride`-th scan, returns
/// within `cfg.min_range..cfg.max_range`), voxel-averaged at `cfg.voxel` so that a surface
/// seen by many scans counts once per voxel.
pub fn kitti360_road(
    data: &Kitti360,
    frames: &[u32],
    cfg: &CloudConfig,
    progress: &dyn Fn(&str, u64, u64),
) -> DataResult<RoadGrid> {
    let velo_to_cam = data.calibration.velo_to_cam();
    let mut acc = VoxelAccumulator::default();
    let scans: Vec<u32> = frames
        .iter()
        .step_by(cfg.scan_stride.max(1))
        .copied()
        .collect();
    for (i, &f) in scans.iter().enumerate() {
        progress("road from the scans", i as u64, scans.len() as u64);
        let Some(frame) = data.frame(f) else {
            continue;
        };
        let to_world = frame.cam_to_world.0.compose(&velo_to_cam);
        for p in data.load_scan(f)? {
            let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let range = pv.norm();
            if range >= cfg.min_range && range <= cfg.max_range {
                acc.add(&to_world.transform_point(&pv), cfg.voxel);
            }
        }
    }
    let points: Vec<[f32; 3]> = acc
        .points()
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    Ok(RoadGrid::from_points(&points, CELL_M))
}

/// One cell's road height from the heights of what lies in it, or NaN.
fn road_height(mut h: Vec<f32>) -> f32 {
    if h.len() < MIN_PER_CELL {
        return f32::NAN;
    }
    h.sort_by(f32::total_cmp);
    // The lowest quantile anchors the road's layer; the road is the layer's median, as a
    // low quantile alone sits under it by the layer's spread.
    let anchor = h[((h.len() - 1) as f64 * QUANTILE).round() as usize];
    let layer: Vec<f32> = h
        .into_iter()
        .filter(|&z| z >= anchor - LAYER_BELOW && z <= anchor + LAYER_ABOVE)
        .collect();
    layer[layer.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn at(x: f32, y: f32, z: f32) -> Gaussian {
        Gaussian {
            mean: [x, y, z],
            ..bytemuck::Zeroable::zeroed()
        }
    }

    #[test]
    fn the_height_is_the_road_under_the_facades_and_none_off_the_map() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        // A road rising 0.5% along x whose Gaussians spread ±3 cm about it, a facade 4 m
        // tall along y = 5, and a few strays half a metre under the road.
        let road = |x: f64| 0.005 * x - 0.3;
        let mut g = Vec::new();
        for _ in 0..20_000 {
            let (x, y) = (rng.random_range(0.0..40.0), rng.random_range(-4.0..6.0));
            let spread: f64 = rng.random_range(-0.03..0.03);
            g.push(at(x as f32, y as f32, (road(x) + spread) as f32));
            let h: f64 = rng.random_range(0.0..4.0);
            g.push(at(x as f32, 5.0, (road(x) + h) as f32));
        }
        for i in 0..40 {
            g.push(at(i as f32, 1.0, (road(i as f64) - 0.5) as f32));
        }
        let grid = RoadGrid::from_gaussians(&g, 2.0);
        for x in [1.0, 13.3, 27.9, 39.0] {
            for y in [-3.0, 0.5, 4.9] {
                let z = grid.height_at(x, y).expect("a road here");
                // Within a cell the road rises 1 cm; its lowest tenth lies 2.4 cm under it.
                assert!(
                    (z - road(x)).abs() < 0.012,
                    "({x}, {y}): {z} against {}",
                    road(x)
                );
            }
        }
        assert_eq!(grid.height_at(-5.0, 0.0), None);
        assert_eq!(grid.height_at(20.0, 50.0), None);
        assert_eq!(RoadGrid::from_gaussians(&[], 2.0).height_at(0.0, 0.0), None);
    }

    #[test]
    fn a_grid_is_rebuilt_from_its_parts_and_mismatched_parts_are_refused() {
        let points: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32 * 0.3, (i / 20) as f32 * 0.3, 0.02])
            .collect();
        let grid = RoadGrid::from_points(&points, 2.0);
        let (origin, cell, nx, ny, z) = grid.parts();
        assert_eq!((nx, ny), (3, 3));
        let back = RoadGrid::from_parts(origin, cell, nx, ny, z.to_vec()).unwrap();
        assert_eq!(back.height_at(1.0, 1.0), Some(0.02f32 as f64));
        assert!(!back.is_empty());
        assert!(RoadGrid::from_parts(origin, cell, nx + 1, ny, z.to_vec()).is_none());
        assert!(RoadGrid::from_parts(origin, 0.0, nx, ny, z.to_vec()).is_none());
        assert!(RoadGrid::from_parts([f64::NAN, 0.0], cell, nx, ny, z.to_vec()).is_none());
        assert!(RoadGrid::default().is_empty());
    }
}
