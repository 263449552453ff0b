#version 450
// Histogram of intersections by depth (1024 log-spaced buckets from NEAR to P.max_depth),
// weighted by tile count: the host picks the depth beyond which to drop when a frame would
// overflow the intersection capacity (farthest first).
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) buffer Hist { uint hist[]; };

void main() {
    uint g = gl_GlobalInvocationID.x;
    uint v = gl_WorkGroupID.y;
    if (g >= P.gaussian_count) {
        return;
    }
    uint slot = v * P.gaussian_count + g;
    uint c = counts[slot];
    if (c == 0u) {
        return;
    }
    float f = log(projected[slot].depth / NEAR) / log(P.max_depth / NEAR);
    uint bucket = uint(clamp(f * 1024.0, 0.0, 1023.0));
    atomicAdd(hist[bucket], c);
}
