#version 450
// Exclusive prefix sum of u32 values, in place, one block of 1024 per workgroup; the block's
// total goes to `sums` for the next level (see src/splat/gpu.rs, `Scan`).
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = length
layout(std430, binding = 0) buffer Data { uint data[]; };
layout(std430, binding = 1) writeonly buffer Sums { uint sums[]; };

shared uint s_totals[256];

void main() {
    uint t = gl_LocalInvocationID.x;
    uint base = gl_WorkGroupID.x * 1024u + t * 4u;
    uint n = P.pass_count;
    uint v[4];
    uint running = 0u;
    for (uint k = 0u; k < 4u; k++) {
        uint i = base + k;
        uint x = i < n ? data[i] : 0u;
        v[k] = running;
        running += x;
    }
    s_totals[t] = running;
    barrier();
    // Hillis-Steele inclusive scan of the 256 thread totals.
    for (uint offset = 1u; offset < 256u; offset <<= 1) {
        uint add = t >= offset ? s_totals[t - offset] : 0u;
        barrier();
        s_totals[t] += add;
        barrier();
    }
    uint before = t > 0u ? s_totals[t - 1u] : 0u;
    for (uint k = 0u; k < 4u; k++) {
        uint i = base + k;
        if (i < n) {
            data[i] = v[k] + before;
        }
    }
    if (t == 255u) {
        sums[gl_WorkGroupID.x] = s_totals[255];
    }
}
