#version 450
// The backward pass of splat_raster: per pixel, back to front from the last contribution,
// the gradients of colour, depth and alpha with respect to each projected Gaussian's 2D mean,
// conic, opacity, colour and depth, summed over pixels with float atomics.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_shader_atomic_float : require
#include "splat_types.glsl"

layout(local_size_x = TILE_SIDE, local_size_y = TILE_SIDE) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer TileStart { uint tile_start[]; };
layout(std430, binding = 2) readonly buffer TileCounts { uint tile_counts[]; };
layout(std430, binding = 3) readonly buffer SortedSlot { uint sorted_slot[]; };
layout(std430, binding = 4) readonly buffer OutT { float out_t[]; };
layout(std430, binding = 5) readonly buffer OutLast { uint out_last[]; };
layout(std430, binding = 6) readonly buffer GradColour { float grad_colour[]; };
layout(std430, binding = 7) readonly buffer GradDepth { float grad_depth[]; };
layout(std430, binding = 8) readonly buffer GradAlpha { float grad_alpha[]; };
layout(std430, binding = 9) buffer ProjGrad { float proj_grad[]; };

shared uint s_slot[TILE_PIXELS];
shared vec2 s_mean[TILE_PIXELS];
shared vec4 s_conic_opacity[TILE_PIXELS];
shared vec4 s_colour_depth[TILE_PIXELS];
shared uint s_max_last;

void add(uint slot, uint k, float value) {
    if (value != 0.0) {
        atomicAdd(proj_grad[slot * PROJ_GRAD + k], value);
    }
}

void main() {
    uint v = gl_WorkGroupID.z;
    uvec2 pix = gl_WorkGroupID.xy * TILE + gl_LocalInvocationID.xy;
    bool inside = pix.x < P.width && pix.y < P.height;
    uint tile = v * P.tiles_x * P.tiles_y + gl_WorkGroupID.y * P.tiles_x + gl_WorkGroupID.x;
    uint start = tile_start[tile];
    uint t_local = gl_LocalInvocationIndex;
    vec2 px = vec2(pix) + 0.5;
    uint i = v * P.width * P.height + pix.y * P.width + pix.x;

    uint last = inside ? out_last[i] : 0u;
    float T = inside ? out_t[i] : 1.0;
    vec3 gc = inside ? vec3(grad_colour[3u * i], grad_colour[3u * i + 1u], grad_colour[3u * i + 2u]) : vec3(0.0);
    float gd = inside ? grad_depth[i] : 0.0;
    float ga = inside ? grad_alpha[i] : 0.0;

    if (t_local == 0u) {
        s_max_last = 0u;
    }
    barrier();
    atomicMax(s_max_last, last);
    barrier();
    uint n = s_max_last;

    // What lies behind the current Gaussian, accumulated back to front.
    vec3 behind_c = vec3(0.0);
    float behind_d = 0.0;
    float behind_a = 0.0;
    uint batches = (n + (TILE_PIXELS - 1u)) / TILE_PIXELS;
    for (uint b = 0u; b < batches; b++) {
        // Batches from the back: entries [lo, lo + TILE_PIXELS).
        uint lo = (batches - 1u - b) * TILE_PIXELS;
        barrier();
        uint k = lo + t_local;
        if (k < n) {
            uint slot = sorted_slot[start + k];
            Projected p = projected[slot];
            s_slot[t_local] = slot;
            s_mean[t_local] = p.mean2d;
            s_conic_opacity[t_local] = vec4(p.conic_radius.xyz, p.opacity);
            s_colour_depth[t_local] = vec4(p.colour.rgb, p.depth);
        }
        barrier();
        uint count = min(TILE_PIXELS, n - lo);
        for (int jj = int(count) - 1; jj >= 0; jj--) {
            uint j = uint(jj);
            if (lo + j >= last) {
                continue;
            }
            vec2 d = px - s_mean[j];
            vec4 co = s_conic_opacity[j];
            float power = -0.5 * (co.x * d.x * d.x + 2.0 * co.y * d.x * d.y + co.z * d.y * d.y);
            if (power > 0.0) {
                continue;
            }
            float falloff = exp(power);
            float raw = co.w * falloff;
            float alpha = min(ALPHA_MAX, raw);
            if (alpha < ALPHA_MIN) {
                continue;
            }
            T = T / (1.0 - alpha);
            float w = alpha * T;
            vec4 cd = s_colour_depth[j];
            float d_alpha = dot(gc, cd.rgb * T - behind_c / (1.0 - alpha));
            d_alpha += gd * (cd.w * T - behind_d / (1.0 - alpha));
            d_alpha += ga * (T - behind_a / (1.0 - alpha));
            behind_c += cd.rgb * w;
            behind_d += cd.w * w;
            behind_a += w;
            uint slot = s_slot[j];
            add(slot, 6u, gc.r * w);
            add(slot, 7u, gc.g * w);
            add(slot, 8u, gc.b * w);
            add(slot, 9u, gd * w);
            if (raw > ALPHA_MAX) {
                continue;
            }
            add(slot, 5u, d_alpha * falloff);
            float d_power = d_alpha * alpha;
            add(slot, 0u, d_power * (co.x * d.x + co.y * d.y));
            add(slot, 1u, d_power * (co.y * d.x + co.z * d.y));
            add(slot, 2u, d_power * -0.5 * d.x * d.x);
            add(slot, 3u, d_power * -d.x * d.y);
            add(slot, 4u, d_power * -0.5 * d.y * d.y);
        }
    }
}
