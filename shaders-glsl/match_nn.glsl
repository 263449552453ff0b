// For each descriptor row of A, the row of B with the largest dot product (cosine similarity
// of unit rows) within one chunk of B: its index and score, at best[chunk * count_a + i].
// The host takes the best over chunks (ties to the lower index, as the CPU reference).
// Included by one kernel per descriptor length, which defines MATCH_QUADS (the row's length
// in vec4s) and MATCH_ROWS (rows of A an invocation holds): with both fixed, every loop below
// unrolls and the rows live in registers.
//
// The shape is llvmpipe's (lavapipe) as much as a GPU's. Each invocation holds MATCH_ROWS
// rows of A in registers, and every lane reads each row of B itself, by texel fetches from a
// uniform texel buffer: on llvmpipe a texel fetch is a vector gather, where a storage-buffer
// load is a loop over the lanes for each 32-bit word and subgroupBroadcast one such loop per
// word broadcast. Loading 8 rows of B, one a lane, and broadcasting them took 39 ms for
// 1024 x 1024 XFeat rows both ways on 2 cores; this 7-9 ms (docs/results.md). Each row of B so
// read serves MATCH_ROWS rows of A.
// B is cut into chunks because llvmpipe stops a loop after 65535 iterations: a chunk keeps
// every loop of an invocation well under that.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#include "match_types.glsl"

layout(local_size_x = MATCH_GROUP) in;
layout(push_constant) uniform Push { MatchParams P; };
// The rows of A and B as texels of 4 floats.
layout(binding = 0) uniform samplerBuffer a;
layout(binding = 1) uniform samplerBuffer b;
layout(std430, binding = 2) writeonly buffer Best { uvec2 best[]; };

void main() {
    uint chunk = gl_WorkGroupID.y;
    uint first = gl_GlobalInvocationID.x * MATCH_ROWS;
    vec4 ra[MATCH_ROWS][MATCH_QUADS];
    [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
        uint row = min(first + r, P.count_a - 1u) * MATCH_QUADS;
        [[unroll]] for (uint q = 0u; q < MATCH_QUADS; q++) {
            ra[r][q] = texelFetch(a, int(row + q));
        }
    }
    uint j0 = chunk * MATCH_CHUNK_ROWS;
    uint j1 = min(j0 + MATCH_CHUNK_ROWS, P.count_b);
    uint best_j[MATCH_ROWS];
    float best_s[MATCH_ROWS];
    [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
        best_j[r] = 0xffffffffu;
        best_s[r] = -3.0e38;
    }
    for (uint j = j0; j < j1; j++) {
        float s[MATCH_ROWS];
        [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
            s[r] = 0.0;
        }
        [[unroll]] for (uint q = 0u; q < MATCH_QUADS; q++) {
            vec4 v = texelFetch(b, int(j * MATCH_QUADS + q));
            [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
                s[r] += dot(ra[r][q], v);
            }
        }
        [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
            if (s[r] > best_s[r]) {
                best_s[r] = s[r];
                best_j[r] = j;
            }
        }
    }
    [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
        if (first + r < P.count_a) {
            best[chunk * P.count_a + first + r] = uvec2(best_j[r], floatBitsToUint(best_s[r]));
        }
    }
}
