#version 450
// Binning, part 1 (see splat_bin.glsl): per (tile, chunk), how many intersections the
// chunk's slots have with the tile. `bins` is zeroed before.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

// A workgroup of 8: on llvmpipe one 8-lane vector, each lane a chunk.
layout(local_size_x = 8) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) readonly buffer Order { uint order[]; };
layout(std430, binding = 3) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 4) buffer Bins { uint bins[]; };
#include "splat_bin.glsl"

void main() {
    uint chunk = gl_GlobalInvocationID.x;
    if (chunk >= P.bin_chunks) {
        return;
    }
    uvec2 range = bin_chunk_range(P, chunk);
    for (uint i = range.x; i < range.y; i++) {
        uint slot = order[i];
        if (counts[slot] == 0u) {
            continue;
        }
        uvec4 t = projected[slot].tiles;
        uint v = slot / P.gaussian_count;
        for (uint ty = t.z; ty < t.w; ty++) {
            for (uint tx = t.x; tx < t.y; tx++) {
                bins[bin_tile(P, v, tx, ty) * P.bin_chunks + chunk] += 1u;
            }
        }
    }
}
