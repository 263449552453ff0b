#version 450
// Scatters every intersection into its tile's segment (tile_start from the prefix sum of the
// per-tile counts). The order inside a segment is arbitrary here; splat_tile_sort orders it.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = intersections
layout(std430, binding = 0) readonly buffer IsectTile { uint isect_tile[]; };
layout(std430, binding = 1) readonly buffer IsectDepth { float isect_depth[]; };
layout(std430, binding = 2) readonly buffer IsectSlot { uint isect_slot[]; };
layout(std430, binding = 3) readonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 4) buffer TileFill { uint tile_fill[]; };
layout(std430, binding = 5) writeonly buffer SortedDepth { float sorted_depth[]; };
layout(std430, binding = 6) writeonly buffer SortedSlot { uint sorted_slot[]; };

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= P.pass_count) {
        return;
    }
    uint tile = isect_tile[i];
    uint pos = tile_start[tile] + atomicAdd(tile_fill[tile], 1u);
    sorted_depth[pos] = isect_depth[i];
    sorted_slot[pos] = isect_slot[i];
}
