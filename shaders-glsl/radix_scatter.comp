#version 450
// LSD radix sort, pass part 2: a stable scatter. Each invocation counts the digits of its
// run of consecutive keys into its own column of shared counters; one walk over the
// columns turns the counts into each (digit, invocation)'s first output position (the
// block's offset from the scanned histogram, plus the keys of that digit in earlier runs);
// then each invocation moves its run in order. Runs are in key order and each is moved in
// order, so equal digits keep their order.
#extension GL_GOOGLE_include_directive : require
#include "radix_types.glsl"

layout(local_size_x = LANES) in;
layout(push_constant) uniform Push { RadixParams R; };
// The keys and values read as texels (radix_hist.comp says why).
layout(binding = 0) uniform usamplerBuffer in_key;
layout(binding = 1) uniform usamplerBuffer in_val;
layout(std430, binding = 2) readonly buffer Hist { uint hist[]; };
layout(std430, binding = 3) writeonly buffer OutKey { uint out_key[]; };
layout(std430, binding = 4) writeonly buffer OutVal { uint out_val[]; };

shared uint s_next[RADIX][LANES];

uint key_at(uint i) {
    return texelFetch(in_key, int(i)).x;
}

uint digit_of(uint key) {
    return (key >> R.shift) & (RADIX - 1u);
}

void main() {
    uint t = gl_LocalInvocationID.x;
    uint block = gl_WorkGroupID.x;
    for (uint d = 0u; d < RADIX; d++) {
        s_next[d][t] = 0u;
    }
    uint first = block * BLOCK + t * RUN;
    uint end = min(first + RUN, R.count);
    for (uint i = first; i < end; i++) {
        s_next[digit_of(key_at(i))][t] += 1u;
    }
    barrier();
    for (uint d = t; d < RADIX; d += LANES) {
        uint next = hist[d * R.blocks + block];
        for (uint l = 0u; l < LANES; l++) {
            uint count = s_next[d][l];
            s_next[d][l] = next;
            next += count;
        }
    }
    barrier();
    for (uint i = first; i < end; i++) {
        uint key = key_at(i);
        uint d = digit_of(key);
        uint pos = s_next[d][t];
        s_next[d][t] = pos + 1u;
        out_key[pos] = key;
        out_val[pos] = texelFetch(in_val, int(i)).x;
    }
}
