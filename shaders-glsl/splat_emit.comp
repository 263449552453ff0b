#version 450
// Writes one intersection per tile each Gaussian touches, the Gaussians taken in depth
// order (nearest first; `order`, from the depth sort), at the offsets of the prefix sum
// over their counts in that order: the key (global tile) and the value (projected slot).
// The intersections of a tile are then in depth order, and the stable sort by tile keeps
// them so. It also counts intersections per tile. Nothing is written past the capacity.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 3) readonly buffer Order { uint order[]; };
layout(std430, binding = 4) writeonly buffer IsectTile { uint isect_tile[]; };
layout(std430, binding = 5) writeonly buffer IsectSlot { uint isect_slot[]; };
layout(std430, binding = 6) buffer TileCounts { uint tile_counts[]; };

void main() {
    uint g = gl_GlobalInvocationID.x;
    if (g >= P.gaussian_count) {
        return;
    }
    // The i-th slot in depth order, over all views.
    uint i = gl_WorkGroupID.y * P.gaussian_count + g;
    uint slot = order[i];
    if (counts[slot] == 0u) {
        return;
    }
    Projected p = projected[slot];
    uint at = offsets[i];
    uint v = slot / P.gaussian_count;
    uint tiles_per_view = P.tiles_x * P.tiles_y;
    for (uint ty = p.tiles.z; ty < p.tiles.w; ty++) {
        for (uint tx = p.tiles.x; tx < p.tiles.y; tx++) {
            if (at >= P.intersection_capacity) {
                return;
            }
            uint tile = v * tiles_per_view + ty * P.tiles_x + tx;
            isect_tile[at] = tile;
            isect_slot[at] = slot;
            atomicAdd(tile_counts[tile], 1u);
            at++;
        }
    }
}
