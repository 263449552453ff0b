#version 450
// Zero-normalised cross-correlation of one query image against a batch of candidate images.
// One workgroup scores one candidate. Two passes over the pixels (means, then centred sums)
// keep f32 accurate where a one-pass sum of squares would cancel.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "ncc_types.glsl"

#define GROUP 256
// Enough slots for subgroups as small as 1 lane would need GROUP; 4 lanes is the smallest seen.
#define MAX_SUBGROUPS (GROUP / 4)
layout(local_size_x = GROUP) in;

layout(push_constant) uniform Push { NccParams params; };
layout(std430, set = 0, binding = 0) readonly buffer Query { float query[]; };
layout(std430, set = 0, binding = 1) readonly buffer Batch { float batch[]; };
layout(std430, set = 0, binding = 2) writeonly buffer Scores { float scores[]; };

shared float s_a[MAX_SUBGROUPS];
shared float s_b[MAX_SUBGROUPS];
shared float s_c[MAX_SUBGROUPS];

// Sums three values over the workgroup: within each subgroup first, then across subgroups
// through shared memory. Every invocation gets the totals in slot 0 after the last barrier.
void reduce3(float a, float b, float c) {
    a = subgroupAdd(a);
    b = subgroupAdd(b);
    c = subgroupAdd(c);
    if (subgroupElect()) {
        s_a[gl_SubgroupID] = a;
        s_b[gl_SubgroupID] = b;
        s_c[gl_SubgroupID] = c;
    }
    barrier();
    if (gl_LocalInvocationID.x == 0) {
        for (uint i = 1; i < gl_NumSubgroups; i++) {
            s_a[0] += s_a[i];
            s_b[0] += s_b[i];
            s_c[0] += s_c[i];
        }
    }
    barrier();
}

void main() {
    uint k = gl_WorkGroupID.x;
    // Uniform across the workgroup, so returning before the barriers is safe.
    if (k >= params.candidate_count) {
        return;
    }
    uint t = gl_LocalInvocationID.x;
    uint n = params.pixel_count;
    uint base = k * n;

    float sum_q = 0.0;
    float sum_r = 0.0;
    for (uint i = t; i < n; i += GROUP) {
        sum_q += query[i];
        sum_r += batch[base + i];
    }
    reduce3(sum_q, sum_r, 0.0);
    float mean_q = s_a[0] / float(n);
    float mean_r = s_b[0] / float(n);
    barrier();

    float qr = 0.0;
    float qq = 0.0;
    float rr = 0.0;
    for (uint i = t; i < n; i += GROUP) {
        float dq = query[i] - mean_q;
        float dr = batch[base + i] - mean_r;
        qr += dq * dr;
        qq += dq * dq;
        rr += dr * dr;
    }
    reduce3(qr, qq, rr);
    if (t == 0) {
        float var_q = s_b[0] / float(n);
        float var_r = s_c[0] / float(n);
        float score = 0.0;
        if (var_q >= params.min_variance && var_r >= params.min_variance) {
            score = clamp(s_a[0] / sqrt(s_b[0] * s_c[0]), -1.0, 1.0);
        }
        scores[k] = score;
    }
}
