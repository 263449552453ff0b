#version 450
// LSD radix sort, pass part 1: how many keys of each 4-bit digit each block of 1024 holds,
// stored digit-major (hist[digit * blocks + block]) so that one exclusive prefix sum over
// the whole array gives every (digit, block) its output offset.
#extension GL_GOOGLE_include_directive : require
#include "radix_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RadixParams R; };
layout(std430, binding = 0) readonly buffer KeysHi { uint keys_hi[]; };
layout(std430, binding = 1) readonly buffer KeysLo { uint keys_lo[]; };
layout(std430, binding = 2) writeonly buffer Hist { uint hist[]; };

shared uint s_hist[RADIX];

void main() {
    uint t = gl_LocalInvocationID.x;
    uint block = gl_WorkGroupID.x;
    if (t < RADIX) {
        s_hist[t] = 0u;
    }
    barrier();
    for (uint k = 0u; k < 4u; k++) {
        uint i = block * BLOCK + t * 4u + k;
        if (i < R.count) {
            uint key = R.word == 0u ? keys_lo[i] : keys_hi[i];
            atomicAdd(s_hist[(key >> R.shift) & (RADIX - 1u)], 1u);
        }
    }
    barrier();
    if (t < RADIX) {
        hist[t * R.blocks + block] = s_hist[t];
    }
}
