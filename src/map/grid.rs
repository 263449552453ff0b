//! The 2D grids of the tile set: each Gaussian belongs to the voxel of its mean's x, y, and
//! each voxel to a region (a larger cell of the same kind); the tile set answers "which
//! voxels lie within R of here, nearest first" from the regions the circle overlaps.

/// A cell of the grid: integer coordinates `floor(x / size)`, `floor(y / size)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VoxelKey {
    pub ix: i32,
    pub iy: i32,
}

impl VoxelKey {
    pub fn of(x: f64, y: f64, size: f64) -> VoxelKey {
        VoxelKey {
            ix: (x / size).floor() as i32,
            iy: (y / size).floor() as i32,
        }
    }

    /// A u64 whose order is the keys' (ix, iy) order: the sort key of the voxel table.
    pub fn hash(&self) -> u64 {
        let ux = (self.ix as i64 + (1i64 << 31)) as u64;
        let uy = (self.iy as i64 + (1i64 << 31)) as u64;
        (ux << 32) | uy
    }

    pub fn from_hash(h: u64) -> VoxelKey {
        VoxelKey {
            ix: ((h >> 32) as i64 - (1i64 << 31)) as i32,
            iy: ((h & 0xffff_ffff) as i64 - (1i64 << 31)) as i32,
        }
    }

    pub fn centre(&self, size: f64) -> [f64; 2] {
        [(self.ix as f64 + 0.5) * size, (self.iy as f64 + 0.5) * size]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_sort_like_coordinates_and_round_trip() {
        let keys = [
            VoxelKey { ix: -5, iy: 3 },
            VoxelKey { ix: -5, iy: -2 },
            VoxelKey { ix: 7, iy: -100 },
            VoxelKey { ix: 0, iy: 0 },
        ];
        for k in keys {
            assert_eq!(VoxelKey::from_hash(k.hash()), k);
        }
        let mut by_key = keys;
        by_key.sort();
        let mut by_hash = keys;
        by_hash.sort_by_key(|k| k.hash());
        assert_eq!(by_key, by_hash);
        assert_eq!(VoxelKey::of(-0.5, 2.3, 1.0), VoxelKey { ix: -1, iy: 2 });
    }
}
