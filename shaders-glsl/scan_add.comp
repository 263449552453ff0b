#version 450
// Adds each block's scanned offset to its 1024 elements (the second half of `Scan`).
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) buffer Data { uint data[]; };
layout(std430, binding = 1) readonly buffer Sums { uint sums[]; };

void main() {
    uint block = gl_WorkGroupID.x;
    uint add = sums[block];
    for (uint k = 0u; k < 4u; k++) {
        uint i = block * 1024u + k * 256u + gl_LocalInvocationID.x;
        if (i < P.pass_count) {
            data[i] += add;
        }
    }
}
