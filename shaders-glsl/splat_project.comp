#version 450
// Projects every Gaussian into every view: EWA covariance, conic, opacity-aware radius, the
// tiles it touches and how many (0 when culled); and the depth sort's key and value of each
// (view, Gaussian) slot: its depth code and the slot. x: Gaussian, y: view.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"
#include "splat_math.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Gaussians { Gaussian gaussians[]; };
layout(std430, binding = 1) readonly buffer Views { View views[]; };
layout(std430, binding = 2) writeonly buffer Proj { Projected projected[]; };
layout(std430, binding = 3) writeonly buffer Counts { uint counts[]; };
layout(std430, binding = 4) writeonly buffer DepthKey { uint depth_key[]; };
layout(std430, binding = 5) writeonly buffer SlotOf { uint slot_of[]; };

void main() {
    uint g = gl_GlobalInvocationID.x;
    uint v = gl_WorkGroupID.y;
    if (g >= P.gaussian_count) {
        return;
    }
    uint slot = v * P.gaussian_count + g;
    Projected p;
    uint count = 0u;
    if (project_gaussian(gaussians[P.gaussian_base + g], views[v], P, p)) {
        count = (p.tiles.y - p.tiles.x) * (p.tiles.w - p.tiles.z);
    }
    projected[slot] = p;
    counts[slot] = count;
    // A culled slot emits nothing: its key does not matter.
    depth_key[slot] = count > 0u ? depth_code(p.depth) : 65535u;
    slot_of[slot] = slot;
}
