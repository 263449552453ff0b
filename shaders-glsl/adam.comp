#version 450
// One Adam step over every Gaussian parameter, in place, with a learning rate per parameter
// kind (mean, log-scale, rotation, colour, opacity logit). Mirrors adam_cpu in src/train/adam.rs.
#extension GL_GOOGLE_include_directive : require
#include "adam_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { AdamParams A; };
layout(std430, binding = 0) buffer Params { float params[]; };
layout(std430, binding = 1) readonly buffer Grads { float grads[]; };
layout(std430, binding = 2) buffer M { float m1[]; };
layout(std430, binding = 3) buffer V { float m2[]; };

float rate(uint k) {
    if (k < 3u) return A.lr_mean;
    if (k < 6u) return A.lr_scale;
    if (k < 10u) return A.lr_rotation;
    if (k < 13u) return A.lr_colour;
    return A.lr_opacity;
}

void main() {
    uint i = gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * 65535u * 256u;
    if (i >= A.count) {
        return;
    }
    float g = grads[i];
    float m = A.beta1 * m1[i] + (1.0 - A.beta1) * g;
    float v = A.beta2 * m2[i] + (1.0 - A.beta2) * g * g;
    m1[i] = m;
    m2[i] = v;
    params[i] -= rate(i % 14u) * (m / A.bias1) / (sqrt(v / A.bias2) + A.eps);
}
