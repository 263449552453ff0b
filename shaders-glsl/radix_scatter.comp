#version 450
// LSD radix sort, pass part 2: a stable scatter. Each thread holds 4 consecutive keys. A
// key's rank among the equal digits before it in its block comes from a block-wide scan of
// the per-thread digit counts, packed two digits to a word (16-bit fields: a block has at
// most 1024 keys) and scanned with subgroup operations, then across subgroups.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "radix_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RadixParams R; };
layout(std430, binding = 0) readonly buffer InHi { uint in_hi[]; };
layout(std430, binding = 1) readonly buffer InLo { uint in_lo[]; };
layout(std430, binding = 2) readonly buffer InVal { uint in_val[]; };
layout(std430, binding = 3) readonly buffer Hist { uint hist[]; };
layout(std430, binding = 4) writeonly buffer OutHi { uint out_hi[]; };
layout(std430, binding = 5) writeonly buffer OutLo { uint out_lo[]; };
layout(std430, binding = 6) writeonly buffer OutVal { uint out_val[]; };

#define WORDS 8u
// Subgroups of at least 4 lanes: at most 64 per workgroup.
shared uint s_sub[64][WORDS];

uint field(uint packed[WORDS], uint d) {
    return (packed[d >> 1] >> (16u * (d & 1u))) & 0xffffu;
}

void main() {
    uint t = gl_LocalInvocationID.x;
    uint block = gl_WorkGroupID.x;
    uint digit[4];
    uint rank[4];
    uint mine[WORDS];
    for (uint w = 0u; w < WORDS; w++) {
        mine[w] = 0u;
    }
    for (uint k = 0u; k < 4u; k++) {
        uint i = block * BLOCK + t * 4u + k;
        digit[k] = RADIX;
        rank[k] = 0u;
        if (i < R.count) {
            uint key = R.word == 0u ? in_lo[i] : in_hi[i];
            uint d = (key >> R.shift) & (RADIX - 1u);
            digit[k] = d;
            rank[k] = field(mine, d);
            mine[d >> 1] += 1u << (16u * (d & 1u));
        }
    }
    uint inclusive[WORDS];
    for (uint w = 0u; w < WORDS; w++) {
        inclusive[w] = subgroupInclusiveAdd(mine[w]);
    }
    if (gl_SubgroupInvocationID == gl_SubgroupSize - 1u) {
        for (uint w = 0u; w < WORDS; w++) {
            s_sub[gl_SubgroupID][w] = inclusive[w];
        }
    }
    barrier();
    if (t == 0u) {
        uint running[WORDS];
        for (uint w = 0u; w < WORDS; w++) {
            running[w] = 0u;
        }
        for (uint sg = 0u; sg < gl_NumSubgroups; sg++) {
            for (uint w = 0u; w < WORDS; w++) {
                uint total = s_sub[sg][w];
                s_sub[sg][w] = running[w];
                running[w] += total;
            }
        }
    }
    barrier();
    uint before[WORDS];
    for (uint w = 0u; w < WORDS; w++) {
        before[w] = s_sub[gl_SubgroupID][w] + inclusive[w] - mine[w];
    }
    for (uint k = 0u; k < 4u; k++) {
        uint d = digit[k];
        if (d < RADIX) {
            uint i = block * BLOCK + t * 4u + k;
            uint pos = hist[d * R.blocks + block] + field(before, d) + rank[k];
            out_hi[pos] = in_hi[i];
            out_lo[pos] = in_lo[i];
            out_val[pos] = in_val[i];
        }
    }
}
