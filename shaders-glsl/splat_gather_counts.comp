#version 450
// The tile counts of the (view, Gaussian) slots in depth order, for the prefix sum that
// gives each its first intersection: counts_in_order[i] = counts[order[i]].
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = slots
layout(std430, binding = 0) readonly buffer Order { uint order[]; };
layout(std430, binding = 1) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 2) writeonly buffer InOrder { uint counts_in_order[]; };

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i < P.pass_count) {
        counts_in_order[i] = counts[order[i]];
    }
}
