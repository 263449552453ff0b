//! The map on disk and in memory: a 2D voxel grid on x, y, a KD-tree over voxel centres, and
//! the memory-mapped tile-set format `tools/pack` writes.

pub mod grid;
pub mod tileset;

pub use grid::{VoxelGrid, VoxelKey};
pub use tileset::{TileSet, TileSetError, VoxelRecord};
