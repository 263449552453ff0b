#version 450
// Nearest neighbours of descriptors of any length that is a multiple of 4 floats (ORB's 256
// bits as floats), one row of A an invocation, every row of B loaded by every invocation:
// slow on llvmpipe (about 1.4 s for 1024 x 1024 rows of 64 floats), where the unrolled
// kernels of match_nn.glsl are 50 times faster but take a minute to compile for 256 floats.
#extension GL_GOOGLE_include_directive : require
#include "match_types.glsl"

layout(local_size_x = MATCH_GROUP) in;
layout(push_constant) uniform Push { MatchParams P; };
layout(std430, binding = 0) readonly buffer A { vec4 a[]; };
layout(std430, binding = 1) readonly buffer B { vec4 b[]; };
layout(std430, binding = 2) writeonly buffer Best { uvec2 best[]; };

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint chunk = gl_WorkGroupID.y;
    if (i >= P.count_a) {
        return;
    }
    uint quads = P.dim / 4u;
    uint j0 = chunk * MATCH_CHUNK_ROWS;
    uint j1 = min(j0 + MATCH_CHUNK_ROWS, P.count_b);
    uint best_j = 0xffffffffu;
    float best_s = -3.0e38;
    for (uint j = j0; j < j1; j++) {
        float s = 0.0;
        for (uint q = 0u; q < quads; q++) {
            s += dot(a[i * quads + q], b[j * quads + q]);
        }
        if (s > best_s) {
            best_s = s;
            best_j = j;
        }
    }
    best[chunk * P.count_a + i] = uvec2(best_j, floatBitsToUint(best_s));
}
