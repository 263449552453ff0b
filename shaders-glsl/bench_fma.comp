#version 450
// The device's FMA rate: each invocation runs `iterations` rounds of eight independent
// vec4 fused multiply-adds (64 flops a round) and writes one float, so nothing is dead code.
// lavapipe stops a shader's loops after 65,535 iterations: callers keep `iterations` below.

layout(local_size_x = 64) in;
layout(push_constant) uniform Push { uint iterations; float seed; };
layout(std430, binding = 0) writeonly buffer Out { float sums[]; };

void main() {
    float s = seed + float(gl_GlobalInvocationID.x) * 1e-7;
    vec4 a0 = vec4(s), a1 = vec4(s + 1.0), a2 = vec4(s + 2.0), a3 = vec4(s + 3.0);
    vec4 a4 = vec4(s + 4.0), a5 = vec4(s + 5.0), a6 = vec4(s + 6.0), a7 = vec4(s + 7.0);
    const vec4 m = vec4(0.999999);
    const vec4 c = vec4(1e-6);
    for (uint i = 0u; i < iterations; i++) {
        a0 = fma(a0, m, c); a1 = fma(a1, m, c); a2 = fma(a2, m, c); a3 = fma(a3, m, c);
        a4 = fma(a4, m, c); a5 = fma(a5, m, c); a6 = fma(a6, m, c); a7 = fma(a7, m, c);
    }
    vec4 t = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
    sums[gl_GlobalInvocationID.x] = t.x + t.y + t.z + t.w;
}
