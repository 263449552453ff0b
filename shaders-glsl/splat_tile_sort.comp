#version 450
// Sorts each tile's segment by (depth, projected slot), one workgroup per tile: a bitonic
// network in its all-ascending form, where missing elements past the segment's end act as
// +infinity and so never move. The total order makes the result deterministic whatever
// order splat_bin's atomics produced.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = tiles in all views
layout(std430, binding = 0) readonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 1) readonly buffer TileCounts { uint tile_counts[]; };
layout(std430, binding = 2) coherent buffer SortedDepth { float sorted_depth[]; };
layout(std430, binding = 3) coherent buffer SortedSlot { uint sorted_slot[]; };

bool less(float da, uint sa, float db, uint sb) {
    return da < db || (da == db && sa < sb);
}

void main() {
    uint tile = gl_WorkGroupID.x + gl_WorkGroupID.y * 65535u;
    if (tile >= P.pass_count) {
        return;
    }
    uint start = tile_start[tile];
    uint n = tile_counts[tile];
    if (n < 2u) {
        return;
    }
    uint m = 1u;
    while (m < n) {
        m <<= 1;
    }
    for (uint k = 2u; k <= m; k <<= 1) {
        for (uint j = k >> 1; j > 0u; j >>= 1) {
            for (uint i = gl_LocalInvocationID.x; i < m; i += 256u) {
                // First step of each merge compares mirror images; later steps halves.
                uint partner = (j == (k >> 1)) ? (i ^ (k - 1u)) : (i ^ j);
                if (partner > i && partner < n) {
                    uint a = start + i;
                    uint b = start + partner;
                    float da = sorted_depth[a];
                    float db = sorted_depth[b];
                    uint sa = sorted_slot[a];
                    uint sb = sorted_slot[b];
                    if (less(db, sb, da, sa)) {
                        sorted_depth[a] = db;
                        sorted_depth[b] = da;
                        sorted_slot[a] = sb;
                        sorted_slot[b] = sa;
                    }
                }
            }
            memoryBarrierBuffer();
            barrier();
        }
    }
}
