#version 450
// Front-to-back compositing of colour, depth (sum of z alpha T) and alpha for one tile
// of one view per workgroup, over the tile's depth-sorted segment, fetched a tile's worth at a time.
// It stops a pixel where T would fall below 1e-4, and the tile once every pixel has stopped
// (trained maps are opaque long before the end of a tile's list); it keeps the final T and
// how far it got for the backward pass.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = TILE_SIDE, local_size_y = TILE_SIDE) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 2) readonly buffer TileCounts { uint tile_counts[]; };
layout(std430, binding = 3) readonly buffer SortedSlot { uint sorted_slot[]; };
layout(std430, binding = 4) writeonly buffer OutColour { float out_colour[]; };
layout(std430, binding = 5) writeonly buffer OutDepth { float out_depth[]; };
layout(std430, binding = 6) writeonly buffer OutAlpha { float out_alpha[]; };
layout(std430, binding = 7) writeonly buffer OutT { float out_t[]; };
layout(std430, binding = 8) writeonly buffer OutLast { uint out_last[]; };

shared vec2 s_mean[TILE_PIXELS];
shared vec4 s_conic_opacity[TILE_PIXELS];
shared vec4 s_colour_depth[TILE_PIXELS];
shared uint s_live;

void main() {
    uint v = gl_WorkGroupID.z;
    uvec2 pix = gl_WorkGroupID.xy * TILE + gl_LocalInvocationID.xy;
    bool inside = pix.x < P.width && pix.y < P.height;
    uint tile = v * P.tiles_x * P.tiles_y + gl_WorkGroupID.y * P.tiles_x + gl_WorkGroupID.x;
    uint start = tile_start[tile];
    // A tile blends at most its MAX_TILE_ENTRIES nearest (see splat_types.glsl).
    uint n = min(tile_counts[tile], MAX_TILE_ENTRIES);
    uint t_local = gl_LocalInvocationIndex;
    vec2 px = vec2(pix) + 0.5;

    float T = 1.0;
    vec3 colour = vec3(0.0);
    float depth = 0.0;
    bool done = !inside;
    uint last = 0u;
    for (uint batch = 0u; batch < n; batch += TILE_PIXELS) {
        if (t_local == 0u) {
            s_live = 0u;
        }
        barrier();
        if (!done) {
            atomicOr(s_live, 1u);
        }
        barrier();
        if (s_live == 0u) {
            break;
        }
        uint k = batch + t_local;
        if (k < n) {
            Projected p = projected[sorted_slot[start + k]];
            s_mean[t_local] = p.mean2d;
            s_conic_opacity[t_local] = vec4(p.conic_radius.xyz, p.opacity);
            s_colour_depth[t_local] = vec4(p.colour.rgb, p.depth);
        }
        barrier();
        uint count = min(TILE_PIXELS, n - batch);
        for (uint j = 0u; j < count && !done; j++) {
            vec2 d = px - s_mean[j];
            vec4 co = s_conic_opacity[j];
            float power = -0.5 * (co.x * d.x * d.x + 2.0 * co.y * d.x * d.y + co.z * d.y * d.y);
            if (power > 0.0) {
                continue;
            }
            float alpha = min(ALPHA_MAX, co.w * exp(power));
            if (alpha < ALPHA_MIN) {
                continue;
            }
            float next = T * (1.0 - alpha);
            if (next < T_MIN) {
                done = true;
                break;
            }
            float w = alpha * T;
            colour += s_colour_depth[j].rgb * w;
            depth += s_colour_depth[j].w * w;
            T = next;
            last = batch + j + 1u;
        }
    }
    if (inside) {
        uint i = v * P.width * P.height + pix.y * P.width + pix.x;
        out_colour[3u * i] = colour.r;
        out_colour[3u * i + 1u] = colour.g;
        out_colour[3u * i + 2u] = colour.b;
        out_depth[i] = depth;
        out_alpha[i] = 1.0 - T;
        out_t[i] = T;
        out_last[i] = last;
    }
}
