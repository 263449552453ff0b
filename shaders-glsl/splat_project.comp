#version 450
// Projects the Gaussians of the blocks the host kept (src/splat/blocks.rs) into each view:
// EWA covariance, conic, opacity-aware radius, the tiles it touches and how many (0 when
// culled); each (view, Gaussian) slot's depth code and whether it emits a tile (1 or 0,
// for splat_compact.comp). x: position in the view's list of blocks, y: view.
// The Gaussians are read as texels of 8 bytes, 7 a Gaussian: on llvmpipe a storage-buffer
// load is a loop over the lanes for each 32-bit word (splat_raster.comp), a texel fetch one
// vector gather.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"
#extension GL_EXT_control_flow_attributes : require
#include "splat_math.glsl"

// BLOCK mirrors BLOCK in src/splat/blocks.rs.
#define BLOCK 256u
layout(local_size_x = BLOCK) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(binding = 0) uniform usamplerBuffer gaussian_texels;
layout(std430, binding = 1) readonly buffer Views { View views[]; };
layout(std430, binding = 2) writeonly buffer Proj { Projected projected[]; };
layout(std430, binding = 3) writeonly buffer Counts { uint counts[]; };
layout(std430, binding = 4) writeonly buffer DepthCode { uint depth_codes[]; };
layout(std430, binding = 5) writeonly buffer Visible { uint visible[]; };
layout(std430, binding = 6) readonly buffer BlockList { uint block_list[]; };

// Gaussian `i` of the buffer, from its 7 texels (the 14 floats in `Gaussian`'s order).
Gaussian fetch_gaussian(uint i) {
    float w[14];
    int at = 7 * int(i);
    [[unroll]] for (int k = 0; k < 7; k++) {
        vec2 t = uintBitsToFloat(texelFetch(gaussian_texels, at + k).xy);
        w[2 * k] = t.x;
        w[2 * k + 1] = t.y;
    }
    Gaussian g;
    g.mean = float[3](w[0], w[1], w[2]);
    g.log_scale = float[3](w[3], w[4], w[5]);
    g.rotation = float[4](w[6], w[7], w[8], w[9]);
    g.colour = float[3](w[10], w[11], w[12]);
    g.opacity_logit = w[13];
    return g;
}

void main() {
    // A workgroup is one block of the view's list (src/splat/blocks.rs): the blocks the
    // host found may reach the image. The other blocks' counts are zeroed before.
    // Its emit flag goes to `visible` in dispatch order (view, list position, lane), which
    // is slot order: a workgroup past its view's list, or a lane past the last Gaussian,
    // flags 0.
    uint v = gl_WorkGroupID.y;
    uint list = v * P.block_stride;
    uint flag_at = (v * gl_NumWorkGroups.x + gl_WorkGroupID.x) * BLOCK + gl_LocalInvocationID.x;
    if (gl_WorkGroupID.x >= block_list[list]) {
        visible[flag_at] = 0u;
        return;
    }
    uint g = block_list[list + 1u + gl_WorkGroupID.x] * BLOCK + gl_LocalInvocationID.x;
    if (g >= P.gaussian_count) {
        visible[flag_at] = 0u;
        return;
    }
    uint slot = v * P.gaussian_count + g;
    Projected p;
    uint count = 0u;
    if (project_gaussian(fetch_gaussian(P.gaussian_base + g), views[v], P, p)) {
        count = (p.tiles.y - p.tiles.x) * (p.tiles.w - p.tiles.z);
    }
    projected[slot] = p;
    counts[slot] = count;
    depth_codes[slot] = depth_code(p.depth);
    visible[flag_at] = count > 0u ? 1u : 0u;
}
