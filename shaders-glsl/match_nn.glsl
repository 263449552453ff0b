// For each descriptor row of A, the row of B with the largest dot product (cosine similarity
// of unit rows) within one chunk of B: its index and score, at best[chunk * count_a + i].
// The host takes the best over chunks (ties to the lower index, as the CPU reference).
// Included by one kernel per descriptor length, which defines MATCH_QUADS (the row's length
// in vec4s) and MATCH_ROWS (rows of A an invocation holds): with both fixed, every loop below
// unrolls and the rows live in registers.
//
// The shape is llvmpipe's (lavapipe) as much as a GPU's: there, a load whose address
// differs between invocations costs one scalar load per lane, a vector operation one
// instruction for the whole SIMD group. So each invocation loads its own MATCH_ROWS rows of
// A once, the first MATCH_TILE lanes of a subgroup each load one row of B, and those rows
// reach every lane by subgroupBroadcast: a row of B is loaded once per subgroup, not once
// per invocation (1,431 ms -> 177 ms for 1024 x 1024 XFeat rows on 2 cores), and
// each row of B so loaded serves MATCH_ROWS rows of A (177 -> 28 ms with 8)..
// B is cut into chunks because llvmpipe stops a loop after 65535 iterations: a chunk keeps
// every loop of an invocation well under that.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_control_flow_attributes : require
#include "match_types.glsl"

layout(local_size_x = MATCH_GROUP) in;
layout(push_constant) uniform Push { MatchParams P; };
layout(std430, binding = 0) readonly buffer A { vec4 a[]; };
layout(std430, binding = 1) readonly buffer B { vec4 b[]; };
layout(std430, binding = 2) writeonly buffer Best { uvec2 best[]; };

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint chunk = gl_WorkGroupID.y;
    uint first = gl_GlobalInvocationID.x * MATCH_ROWS;
    vec4 ra[MATCH_ROWS][MATCH_QUADS];
    [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
        uint row = min(first + r, P.count_a - 1u) * MATCH_QUADS;
        [[unroll]] for (uint q = 0u; q < MATCH_QUADS; q++) {
            ra[r][q] = a[row + q];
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
    for (uint base = j0; base < j1; base += MATCH_TILE) {
        // Lane k holds row base + k of B (lanes past the tile load a copy of a valid row).
        uint mine = min(base + (lane % MATCH_TILE), P.count_b - 1u) * MATCH_QUADS;
        vec4 rb[MATCH_QUADS];
        [[unroll]] for (uint q = 0u; q < MATCH_QUADS; q++) {
            rb[q] = b[mine + q];
        }
        [[unroll]] for (uint k = 0u; k < MATCH_TILE; k++) {
            float s[MATCH_ROWS];
            [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
                s[r] = 0.0;
            }
            [[unroll]] for (uint q = 0u; q < MATCH_QUADS; q++) {
                vec4 v = subgroupBroadcast(rb[q], k);
                [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
                    s[r] += dot(ra[r][q], v);
                }
            }
            [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
                if (base + k < j1 && s[r] > best_s[r]) {
                    best_s[r] = s[r];
                    best_j[r] = base + k;
                }
            }
        }
    }
    [[unroll]] for (uint r = 0u; r < MATCH_ROWS; r++) {
        if (first + r < P.count_a) {
            best[chunk * P.count_a + first + r] = uvec2(best_j[r], floatBitsToUint(best_s[r]));
        }
    }
}
