#version 450
// LSD radix sort, pass part 1: how many keys of each 4-bit digit each block of BLOCK holds,
// stored digit-major (hist[digit * blocks + block]) so that one exclusive prefix sum over
// the whole array gives every (digit, block) its output offset. Each invocation counts its
// run into its own column of shared counters (no atomics), then the columns are summed.
#extension GL_GOOGLE_include_directive : require
#include "radix_types.glsl"

layout(local_size_x = LANES) in;
layout(push_constant) uniform Push { RadixParams R; };
// The keys as texels (a texel fetch is one vector gather on llvmpipe, a storage-buffer
// load a loop over the lanes: splat_raster.comp).
layout(binding = 0) uniform usamplerBuffer keys;
layout(std430, binding = 1) writeonly buffer Hist { uint hist[]; };

shared uint s_count[RADIX][LANES];

void main() {
    uint t = gl_LocalInvocationID.x;
    uint block = gl_WorkGroupID.x;
    for (uint d = 0u; d < RADIX; d++) {
        s_count[d][t] = 0u;
    }
    uint first = block * BLOCK + t * RUN;
    uint end = min(first + RUN, R.count);
    for (uint i = first; i < end; i++) {
        s_count[(texelFetch(keys, int(i)).x >> R.shift) & (RADIX - 1u)][t] += 1u;
    }
    barrier();
    for (uint d = t; d < RADIX; d += LANES) {
        uint total = 0u;
        for (uint l = 0u; l < LANES; l++) {
            total += s_count[d][l];
        }
        hist[d * R.blocks + block] = total;
    }
}
