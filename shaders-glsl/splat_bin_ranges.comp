#version 450
// Binning, part 2 (see splat_bin.glsl), after the scan of `bins`: each tile's first
// intersection and how many it has, for the rasteriser. P.pass_count = tiles. `bins` has one
// counter past the last tile's, zero before the scan, so it ends as the total.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Bins { uint bins[]; };
layout(std430, binding = 1) writeonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 2) writeonly buffer TileCounts { uint tile_counts[]; };

void main() {
    uint tile = gl_GlobalInvocationID.x;
    if (tile >= P.pass_count) {
        return;
    }
    // Past the intersections kept nothing is placed (splat_bin_walk.comp).
    uint start = min(bins[tile * P.bin_chunks], P.bin_kept);
    uint end = min(bins[(tile + 1u) * P.bin_chunks], P.bin_kept);
    tile_start[tile] = start;
    tile_counts[tile] = end - start;
}
