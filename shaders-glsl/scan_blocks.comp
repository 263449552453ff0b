#version 450
// Exclusive prefix sum of u32 values, in place, one block of 1024 per workgroup; the block's
// total goes to `sums` for the next level (see src/splat/gpu.rs, `Scan`). A workgroup is
// SCAN_LANES invocations, each scanning a run of 1024 / SCAN_LANES consecutive values
// serially; the runs' totals are then scanned across the lanes (the workgroup is one
// subgroup). On llvmpipe 8 invocations are one 8-lane vector with no barrier to switch at:
// 256 invocations and a tree over shared memory (17 barriers) took 10-15 ms a render.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "splat_types.glsl"

#define SCAN_LANES 8u
#define SCAN_RUN (1024u / SCAN_LANES)

layout(local_size_x = SCAN_LANES) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) buffer Data { uint data[]; };
layout(std430, binding = 1) writeonly buffer Sums { uint sums[]; };

void main() {
    uint t = gl_LocalInvocationID.x;
    uint first = gl_WorkGroupID.x * 1024u + t * SCAN_RUN;
    uint end = min(first + SCAN_RUN, P.pass_count);
    uint total = 0u;
    for (uint i = first; i < end; i++) {
        total += data[i];
    }
    uint running = subgroupExclusiveAdd(total);
    uint block_total = subgroupAdd(total);
    for (uint i = first; i < end; i++) {
        uint x = data[i];
        data[i] = running;
        running += x;
    }
    if (t == 0u) {
        sums[gl_WorkGroupID.x] = block_total;
    }
}
