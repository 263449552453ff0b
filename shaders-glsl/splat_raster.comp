#version 450
// Front-to-back compositing of colour, depth (sum of z alpha T) and alpha for one tile of
// one view per workgroup, over the tile's depth-sorted segment. An invocation is one column
// of the tile and blends its TILE_SIDE pixels together: each intersection is read once per
// column, not once per pixel, and nothing is staged in shared memory, so there is no
// barrier. On llvmpipe a workgroup's 8 columns are one 8-lane vector (docs/results.md); on a
// GPU a workgroup of 8 fills a quarter of a 32-lane subgroup: a shape to revisit when one
// is measured.
// A pixel stops where T would fall below 1e-4, the tile once all its pixels have stopped
// (trained maps are opaque long before the end of a tile's list); a pixel keeps the final T
// and how far it got for the backward pass.
//
// Every lane reads every entry itself, from uniform texel buffers. On llvmpipe (Mesa 22.3) a
// storage-buffer load is a loop over the lanes for each 32-bit word, and subgroupBroadcast is
// one such loop for each word broadcast: lanes loading 8 entries and broadcasting them took
// 162-195 ms of `bench render --map` at 704x188, texel fetches of the entry by every lane
// 115-132 ms (docs/results.md). A texel fetch is a vector gather.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_control_flow_attributes : require
#include "splat_types.glsl"
#include "splat_falloff.glsl"

layout(local_size_x = TILE_SIDE) in;
layout(push_constant) uniform Push { RenderParams P; };
// `Projected` as 4 texels of 16 bytes (the first three are read), and the sorted slots.
layout(binding = 0) uniform usamplerBuffer projected_texels;
layout(std430, binding = 1) readonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 2) readonly buffer TileCounts { uint tile_counts[]; };
layout(binding = 3) uniform usamplerBuffer sorted_slot_texels;
layout(std430, binding = 4) writeonly buffer OutColour { float out_colour[]; };
layout(std430, binding = 5) writeonly buffer OutDepth { float out_depth[]; };
layout(std430, binding = 6) writeonly buffer OutAlpha { float out_alpha[]; };
layout(std430, binding = 7) writeonly buffer OutT { float out_t[]; };
layout(std430, binding = 8) writeonly buffer OutLast { uint out_last[]; };

void main() {
    uint v = gl_WorkGroupID.z;
    uvec2 pix0 = gl_WorkGroupID.xy * TILE + uvec2(gl_LocalInvocationID.x, 0u);
    uint tile = v * P.tiles_x * P.tiles_y + gl_WorkGroupID.y * P.tiles_x + gl_WorkGroupID.x;
    uint start = tile_start[tile];
    // A tile blends at most its MAX_TILE_ENTRIES nearest (see splat_types.glsl).
    uint n = min(tile_counts[tile], MAX_TILE_ENTRIES);
    float px = float(pix0.x) + 0.5;

    float T[TILE_SIDE];
    vec4 acc[TILE_SIDE];   // colour, depth
    uint last[TILE_SIDE];
    bool live[TILE_SIDE];
    uint alive = 0u;
    for (uint r = 0u; r < TILE; r++) {
        T[r] = 1.0;
        acc[r] = vec4(0.0);
        last[r] = 0u;
        live[r] = pix0.x < P.width && pix0.y + r < P.height;
        alive += live[r] ? 1u : 0u;
    }
    // Whether any pixel of the tile is still live is asked every TILE entries (asked at every
    // entry it cost 15% more), and the TILE entries between are a loop of a constant count
    // with a guard, which the compiler can unroll (bounded by n instead it cost 30% more).
    for (uint k0 = 0u; k0 < n && subgroupAny(alive > 0u); k0 += TILE) {
        [[unroll]] for (uint j = 0u; j < TILE; j++) {
            uint k = k0 + j;
            if (k >= n) {
                continue;
            }
            int slot = int(texelFetch(sorted_slot_texels, int(start + k)).x);
            vec4 mean_depth_opacity = uintBitsToFloat(texelFetch(projected_texels, 4 * slot));
            vec4 conic = uintBitsToFloat(texelFetch(projected_texels, 4 * slot + 1));
            vec3 colour = uintBitsToFloat(texelFetch(projected_texels, 4 * slot + 2)).rgb;
            vec2 mean = mean_depth_opacity.xy;
            float opacity = mean_depth_opacity.w;
            vec4 cd = vec4(colour, mean_depth_opacity.z);
            float dx = px - mean.x;
            float row_ratio = exp(-conic.z);
            Falloff f;
            [[unroll]] for (uint r = 0u; r < TILE; r++) {
                if (r % FALLOFF_CHAIN == 0u) {
                    f = falloff_start(conic.xyz, dx, float(pix0.y + r) + 0.5 - mean.y);
                }
                float power = f.power;
                float alpha = min(ALPHA_MAX, opacity * f.falloff);
                falloff_next(f, conic.z, row_ratio);
                if (live[r] && power <= 0.0 && alpha >= ALPHA_MIN) {
                    float next = T[r] * (1.0 - alpha);
                    if (next < T_MIN) {
                        live[r] = false;
                        alive -= 1u;
                    } else {
                        acc[r] += cd * (alpha * T[r]);
                        T[r] = next;
                        last[r] = k + 1u;
                    }
                }
            }
        }
    }
    for (uint r = 0u; r < TILE; r++) {
        uvec2 pix = pix0 + uvec2(0u, r);
        if (pix.x < P.width && pix.y < P.height) {
            uint i = v * P.width * P.height + pix.y * P.width + pix.x;
            out_colour[3u * i] = acc[r].r;
            out_colour[3u * i + 1u] = acc[r].g;
            out_colour[3u * i + 2u] = acc[r].b;
            out_depth[i] = acc[r].w;
            out_alpha[i] = 1.0 - T[r];
            out_t[i] = T[r];
            out_last[i] = last[r];
        }
    }
}
