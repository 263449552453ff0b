//! Submap selection: the voxels within a radius of a position, nearest first, filled into a
//! fixed capacity of Gaussians (the GPU submap), and laid out in stored order. What does not
//! fit is the farthest and is counted, never silently lost.

use super::tileset::{TileSet, TileSetError};
use crate::splat::Gaussian;

#[derive(Debug, Clone, Default)]
pub struct Submap {
    pub gaussians: Vec<Gaussian>,
    /// Voxels taken whole.
    pub voxels: usize,
    /// Voxels within the radius left out for want of capacity (the farthest).
    pub voxels_left_out: usize,
    /// Distance of the farthest voxel taken, metres.
    pub reach: f64,
}

/// The Gaussians of the voxels within `radius` of `(x, y)`, the nearest voxels first up to
/// `capacity` (a voxel is taken whole or not at all), laid out in the voxels' stored order.
pub fn select(
    set: &TileSet,
    x: f64,
    y: f64,
    radius: f64,
    capacity: usize,
) -> Result<Submap, TileSetError> {
    let mut out = Submap::default();
    let (mut full, mut taken, mut total) = (false, Vec::new(), 0usize);
    for (index, distance) in set.within(x, y, radius)? {
        let count = set.voxels()[index].count as usize;
        full |= total + count > capacity;
        if full {
            out.voxels_left_out += 1;
            continue;
        }
        taken.push(index);
        total += count;
        out.voxels += 1;
        out.reach = distance;
    }
    // Nearest first decides which voxels fit; stored order (each region's voxels in key
    // order) is how they are laid out, so that runs of Gaussians are neighbours: the
    // renderer culls runs of 256 whose bounds miss the view (`splat::blocks`), and runs
    // gathered nearest first spanned a median 49 m.
    taken.sort_unstable();
    out.gaussians.reserve(total);
    for g in set.gaussians_of_each(&taken)? {
        out.gaussians.extend_from_slice(g);
    }
    Ok(out)
}
