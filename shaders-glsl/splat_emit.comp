#version 450
// Writes one intersection per tile each Gaussian touches, at the offsets of the prefix sum:
// the radix sort's key (global tile, and depth as a 16-bit log-spaced code: steps of 1.7e-4
// relative, fine enough for front-to-back order and half the sort passes of the float's 32
// bits) and value (projected slot); and counts intersections per tile. Nothing
// is written past the intersection capacity.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 3) writeonly buffer IsectTile { uint isect_tile[]; };
layout(std430, binding = 4) writeonly buffer IsectDepth { uint isect_depth[]; };
layout(std430, binding = 5) writeonly buffer IsectSlot { uint isect_slot[]; };
layout(std430, binding = 6) buffer TileCounts { uint tile_counts[]; };

void main() {
    uint g = gl_GlobalInvocationID.x;
    uint v = gl_WorkGroupID.y;
    if (g >= P.gaussian_count) {
        return;
    }
    uint slot = v * P.gaussian_count + g;
    if (counts[slot] == 0u) {
        return;
    }
    Projected p = projected[slot];
    uint i = offsets[slot];
    uint tiles_per_view = P.tiles_x * P.tiles_y;
    float code = log(p.depth / NEAR) / log(DEPTH_CODE_FAR / NEAR);
    uint depth_code = uint(clamp(code, 0.0, 1.0) * 65535.0 + 0.5);
    for (uint ty = p.tiles.z; ty < p.tiles.w; ty++) {
        for (uint tx = p.tiles.x; tx < p.tiles.y; tx++) {
            if (i >= P.intersection_capacity) {
                return;
            }
            uint tile = v * tiles_per_view + ty * P.tiles_x + tx;
            isect_tile[i] = tile;
            isect_depth[i] = depth_code;
            isect_slot[i] = slot;
            atomicAdd(tile_counts[tile], 1u);
            i++;
        }
    }
}
