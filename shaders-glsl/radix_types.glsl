// Mirrors `RadixParams` in src/splat/gpu.rs (16 bytes): one pass of the LSD radix sort.
struct RadixParams {
    uint count;    // keys to sort
    uint shift;    // bit offset of this pass's digit
    uint blocks;   // workgroups of BLOCK keys
    uint pad;
};

#define RADIX_BITS 8u
#define RADIX 256u
#define BLOCK 4096u
// A block is shared by LANES invocations, each counting and moving a run of BLOCK / LANES
// consecutive keys serially. On llvmpipe 8 invocations are one 8-lane vector, so a block
// has one coroutine to switch at a barrier and no subgroup scan: with 256 invocations of 4
// keys each (a GPU's shape) a scatter pass took 105 ms over 1.1 M keys, with 8 it takes 72
// (docs/results.md). On a GPU this leaves most lanes idle: a shape to revisit when one is
// measured. A block's fixed work, zeroing its RADIX x LANES counters and walking them, is
// about what counting 1024 keys costs, so a block holds 4096 (BLOCK mirrors SORT_BLOCK in
// src/splat/gpu.rs).
#define LANES 8u
#define RUN (BLOCK / LANES)
