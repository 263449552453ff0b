#version 450
// The first pass of `Scan` (src/splat/gpu.rs): each block of SCAN_BLOCK values' total into
// `sums`, which the next level scans. A workgroup is SCAN_LANES invocations (on llvmpipe one
// 8-lane vector, with no barrier to switch at), each summing a run of SCAN_BLOCK / SCAN_LANES
// values.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "splat_types.glsl"

#define SCAN_RUN (SCAN_BLOCK / SCAN_LANES)

layout(local_size_x = SCAN_LANES) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) readonly buffer Data { uint data[]; };
layout(std430, binding = 1) writeonly buffer Sums { uint sums[]; };

void main() {
    uint first = gl_WorkGroupID.x * SCAN_BLOCK + gl_LocalInvocationID.x * SCAN_RUN;
    uint end = min(first + SCAN_RUN, P.pass_count);
    uint total = 0u;
    for (uint i = first; i < end; i++) {
        total += data[i];
    }
    uint block_total = subgroupAdd(total);
    if (gl_LocalInvocationID.x == 0u) {
        sums[gl_WorkGroupID.x] = block_total;
    }
}
