#version 450
// The backward pass of splat_raster: back to front from each pixel's last contribution, the
// gradients of colour, depth and alpha with respect to each projected Gaussian's 2D mean,
// conic, opacity, colour and depth. Mirrors backward_params in src/splat/cpu.rs.
//
// The shape is the forward pass's: a workgroup is one tile, an invocation one column of it
// holding its TILE_SIDE pixels, and every lane reads each entry itself as texels
// (splat_raster.comp says why). An entry's gradients are summed over the column's pixels in
// registers, then over the tile's columns with one subgroup reduction, and added to the
// Gaussian's once per tile: per-pixel float atomics, up to ten for each pixel and entry, were
// most of a training iteration on llvmpipe, where an atomic is a loop over the lanes.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_shader_atomic_float : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_KHR_shader_subgroup_basic : require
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
layout(std430, binding = 4) readonly buffer OutT { float out_t[]; };
layout(std430, binding = 5) readonly buffer OutLast { uint out_last[]; };
layout(std430, binding = 6) readonly buffer GradColour { float grad_colour[]; };
layout(std430, binding = 7) readonly buffer GradDepth { float grad_depth[]; };
layout(std430, binding = 8) readonly buffer GradAlpha { float grad_alpha[]; };
layout(std430, binding = 9) buffer ProjGrad { float proj_grad[]; };

void main() {
    uint v = gl_WorkGroupID.z;
    uvec2 pix0 = gl_WorkGroupID.xy * TILE + uvec2(gl_LocalInvocationID.x, 0u);
    uint tile = v * P.tiles_x * P.tiles_y + gl_WorkGroupID.y * P.tiles_x + gl_WorkGroupID.x;
    uint start = tile_start[tile];
    float px = float(pix0.x) + 0.5;

    // Per pixel of the column: the final T, divided back entry by entry; how far the forward
    // pass got; the incoming gradients; and what lies behind, accumulated back to front.
    float T[TILE_SIDE];
    uint last[TILE_SIDE];
    vec3 gc[TILE_SIDE];
    vec2 gda[TILE_SIDE];        // depth, alpha
    vec4 behind[TILE_SIDE];     // colour, depth
    float behind_a[TILE_SIDE];
    uint n_column = 0u;
    [[unroll]] for (uint r = 0u; r < TILE; r++) {
        bool inside = pix0.x < P.width && pix0.y + r < P.height;
        uint i = v * P.width * P.height + (pix0.y + r) * P.width + pix0.x;
        last[r] = inside ? out_last[i] : 0u;
        T[r] = inside ? out_t[i] : 1.0;
        gc[r] = inside ? vec3(grad_colour[3u * i], grad_colour[3u * i + 1u], grad_colour[3u * i + 2u]) : vec3(0.0);
        gda[r] = inside ? vec2(grad_depth[i], grad_alpha[i]) : vec2(0.0);
        behind[r] = vec4(0.0);
        behind_a[r] = 0.0;
        n_column = max(n_column, last[r]);
    }
    uint n = subgroupMax(n_column);

    // Blocks of TILE entries from the back, each a loop of constant count (llvmpipe's limit
    // of 65,535 loop iterations counts the outer loop only once it is unrolled).
    uint blocks = (n + TILE - 1u) / TILE;
    for (uint b = 0u; b < blocks; b++) {
        uint k0 = (blocks - 1u - b) * TILE;
        [[unroll]] for (int jj = TILE_SIDE - 1; jj >= 0; jj--) {
            uint k = k0 + uint(jj);
            if (k >= n) {
                continue;
            }
            int slot = int(texelFetch(sorted_slot_texels, int(start + k)).x);
            vec4 mean_depth_opacity = uintBitsToFloat(texelFetch(projected_texels, 4 * slot));
            vec4 conic = uintBitsToFloat(texelFetch(projected_texels, 4 * slot + 1));
            vec3 colour = uintBitsToFloat(texelFetch(projected_texels, 4 * slot + 2)).rgb;
            vec2 mean = mean_depth_opacity.xy;
            float depth = mean_depth_opacity.z;
            float opacity = mean_depth_opacity.w;
            float dx = px - mean.x;
            // This column's sums: 2D mean, conic (a, b, c), opacity; colour; depth.
            vec2 g_mean = vec2(0.0);
            vec3 g_conic = vec3(0.0);
            float g_opacity = 0.0;
            vec4 g_colour_depth = vec4(0.0);
            float row_ratio = exp(-conic.z);
            Falloff f;
            [[unroll]] for (uint r = 0u; r < TILE; r++) {
                float dy = float(pix0.y + r) + 0.5 - mean.y;
                if (r % FALLOFF_CHAIN == 0u) {
                    f = falloff_start(conic.xyz, dx, dy);
                }
                float power = f.power;
                float falloff = f.falloff;
                falloff_next(f, conic.z, row_ratio);
                float raw = opacity * falloff;
                float alpha = min(ALPHA_MAX, raw);
                if (k < last[r] && power <= 0.0 && alpha >= ALPHA_MIN) {
                    T[r] = T[r] / (1.0 - alpha);
                    float w = alpha * T[r];
                    float keep = 1.0 / (1.0 - alpha);
                    float d_alpha = dot(gc[r], colour * T[r] - behind[r].rgb * keep);
                    d_alpha += gda[r].x * (depth * T[r] - behind[r].w * keep);
                    d_alpha += gda[r].y * (T[r] - behind_a[r] * keep);
                    behind[r] += vec4(colour, depth) * w;
                    behind_a[r] += w;
                    g_colour_depth += vec4(gc[r], gda[r].x) * w;
                    if (raw <= ALPHA_MAX) {
                        g_opacity += d_alpha * falloff;
                        float d_power = d_alpha * alpha;
                        g_mean += d_power * vec2(conic.x * dx + conic.y * dy, conic.y * dx + conic.z * dy);
                        g_conic += d_power * vec3(-0.5 * dx * dx, -dx * dy, -0.5 * dy * dy);
                    }
                }
            }
            bool touched = g_colour_depth != vec4(0.0) || g_opacity != 0.0 || g_mean != vec2(0.0);
            if (!subgroupAny(touched)) {
                continue;
            }
            float sums[PROJ_GRAD] = float[PROJ_GRAD](
                subgroupAdd(g_mean.x), subgroupAdd(g_mean.y),
                subgroupAdd(g_conic.x), subgroupAdd(g_conic.y), subgroupAdd(g_conic.z),
                subgroupAdd(g_opacity),
                subgroupAdd(g_colour_depth.r), subgroupAdd(g_colour_depth.g),
                subgroupAdd(g_colour_depth.b), subgroupAdd(g_colour_depth.w));
            if (subgroupElect()) {
                [[unroll]] for (uint q = 0u; q < PROJ_GRAD; q++) {
                    if (sums[q] != 0.0) {
                        atomicAdd(proj_grad[uint(slot) * PROJ_GRAD + q], sums[q]);
                    }
                }
            }
        }
    }
}
