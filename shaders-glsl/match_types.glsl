// Mirrors `MatchParams` in src/features/matching.rs, field for field (#[repr(C)], 16 bytes).
struct MatchParams {
    uint count_a;  // rows of A
    uint count_b;  // rows of B
    uint dim;      // floats per descriptor row, a multiple of 4 (MATCH_QUADS * 4 where fixed)
    uint pad0;
};

// Rows of B one invocation scores (mirrors CHUNK_ROWS in matching.rs).
#define MATCH_CHUNK_ROWS 256u

// Invocations a workgroup (mirrors GROUP in matching.rs).
#define MATCH_GROUP 64
