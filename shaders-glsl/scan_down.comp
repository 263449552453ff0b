#version 450
// The second pass of `Scan` (src/splat/gpu.rs): the exclusive prefix sum of a block of
// SCAN_BLOCK values, in place, from the block's offset (its entry of `sums`, scanned by the
// level above; 0 where the level is one block). The block goes in parts of SCAN_LANES runs of
// SCAN_HELD values, each run held in one invocation's registers between its total and its
// prefixes, so a value is read once here and once by scan_reduce.comp, and written once.
// (A run of 128 summed, then read again to be written, then offset by a third pass read
// each value three times and wrote it twice: the scans took 20 ms of a 200 ms render.)
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_EXT_control_flow_attributes : require
#include "splat_types.glsl"

#define SCAN_HELD 16u
#define SCAN_PART (SCAN_LANES * SCAN_HELD)

layout(local_size_x = SCAN_LANES) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) buffer Data { uint data[]; };
layout(std430, binding = 1) readonly buffer Sums { uint sums[]; };

void main() {
    uint running = gl_NumWorkGroups.x > 1u ? sums[gl_WorkGroupID.x] : 0u;
    uint base = gl_WorkGroupID.x * SCAN_BLOCK + gl_LocalInvocationID.x * SCAN_HELD;
    for (uint part = 0u; part < SCAN_BLOCK / SCAN_PART; part++) {
        uint first = base + part * SCAN_PART;
        uint held[SCAN_HELD];
        uint total = 0u;
        [[unroll]] for (uint j = 0u; j < SCAN_HELD; j++) {
            uint i = first + j;
            held[j] = i < P.pass_count ? data[i] : 0u;
            total += held[j];
        }
        uint prefix = running + subgroupExclusiveAdd(total);
        [[unroll]] for (uint j = 0u; j < SCAN_HELD; j++) {
            uint i = first + j;
            if (i < P.pass_count) {
                data[i] = prefix;
            }
            prefix += held[j];
        }
        running += subgroupAdd(total);
    }
}
