#version 450
// Binning, part 3 (see splat_bin.glsl): each chunk walks its slots in depth order again and
// writes each intersection's slot at its (tile, chunk) counter, which it then bumps. Nothing
// is written past the intersections kept (the capacity).
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 8) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) readonly buffer Order { uint order[]; };
layout(std430, binding = 3) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 4) buffer Bins { uint bins[]; };
layout(std430, binding = 5) writeonly buffer SortedSlot { uint sorted_slot[]; };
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
                uint at = bin_tile(P, v, tx, ty) * P.bin_chunks + chunk;
                uint pos = bins[at];
                bins[at] = pos + 1u;
                if (pos < P.bin_kept) {
                    sorted_slot[pos] = slot;
                }
            }
        }
    }
}
