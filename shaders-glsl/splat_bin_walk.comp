#version 450
// Binning's walk (see splat_bin.glsl), in two passes of one kernel (P.bin_pass):
//   0: per (tile, chunk), how many intersections the chunk's slots have with the tile
//      (`bins` zeroed before);
//   1: after the scan, each intersection's slot written at its (tile, chunk) counter, which
//      is then bumped. Nothing is written past the intersections kept (the capacity).
// One kernel, so that both passes find the same tiles to the last rounding: a Gaussian's
// tiles in each of its rows are those its ellipse reaches (`bin_row_span`), not the whole
// box that the projection counted. The reads are texel fetches (splat_raster.comp says why),
// and the counters and the sorted slots are storage texels: on llvmpipe their loads and
// stores at the lanes' different addresses took 20% less than a storage buffer's.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

// A workgroup of 8: on llvmpipe one 8-lane vector, each lane a chunk.
layout(local_size_x = 8) in;
layout(push_constant) uniform Push { RenderParams P; };
// `Projected` as 4 texels of 16 bytes, and the slots in depth order.
layout(binding = 0) uniform usamplerBuffer projected_texels;
layout(binding = 1) uniform usamplerBuffer order_texels;
layout(std430, binding = 2) readonly buffer Offsets { uint offsets[]; };
layout(binding = 3, r32ui) uniform uimageBuffer bins;
layout(binding = 4, r32ui) uniform writeonly uimageBuffer sorted_slot;
#include "splat_bin.glsl"

void main() {
    uint chunk = gl_GlobalInvocationID.x;
    if (chunk >= P.bin_chunks) {
        return;
    }
    uvec2 range = bin_chunk_range(P, chunk);
    if (range.x >= range.y) {
        return;
    }
    for (uint i = bin_slot_at(range.x, P.pass_count); i < P.pass_count && offsets[i] < range.y;
         i++) {
        uint slot = texelFetch(order_texels, int(i)).x;
        int at = 4 * int(slot);
        vec4 mean_depth_opacity = uintBitsToFloat(texelFetch(projected_texels, at));
        vec3 conic = uintBitsToFloat(texelFetch(projected_texels, at + 1)).xyz;
        uvec4 box = texelFetch(projected_texels, at + 3);
        BinEllipse e = bin_ellipse(mean_depth_opacity.xy, conic, mean_depth_opacity.w);
        uint v = slot / P.gaussian_count;
        // This chunk's part of the slot's box, [lo, hi) of its tiles row-major.
        uint width = box.y - box.x;
        uint lo = max(range.x, offsets[i]) - offsets[i];
        uint hi = min(range.y - offsets[i], width * (box.w - box.z));
        for (uint r = lo / width; r * width < hi; r++) {
            uint ty = box.z + r;
            uvec2 span = bin_row_span(e, box, ty);
            uint x0 = max(span.x, box.x + (lo > r * width ? lo - r * width : 0u));
            uint x1 = min(span.y, box.x + min(width, hi - r * width));
            for (uint tx = x0; tx < x1; tx++) {
                uint counter = bin_tile(P, v, tx, ty) * P.bin_chunks + chunk;
                uint pos = imageLoad(bins, int(counter)).x;
                imageStore(bins, int(counter), uvec4(pos + 1u));
                if (P.bin_pass == 1u && pos < P.bin_kept) {
                    imageStore(sorted_slot, int(pos), uvec4(slot));
                }
            }
        }
    }
}
