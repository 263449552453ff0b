#version 450
// Adds each block's scanned offset to its 1024 elements (the second half of `Scan`), each
// of 8 invocations a run of 128 (scan_blocks.comp says why).
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 8) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) buffer Data { uint data[]; };
layout(std430, binding = 1) readonly buffer Sums { uint sums[]; };

void main() {
    uint block = gl_WorkGroupID.x;
    uint add = sums[block];
    uint first = block * 1024u + gl_LocalInvocationID.x * 128u;
    uint end = min(first + 128u, P.pass_count);
    for (uint i = first; i < end; i++) {
        data[i] += add;
    }
}
