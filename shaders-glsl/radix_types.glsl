// Mirrors `RadixParams` in src/splat/gpu.rs (16 bytes): one pass of the LSD radix sort.
struct RadixParams {
    uint count;    // keys to sort
    uint shift;    // bit offset of this pass's 4-bit digit
    uint word;     // 0: the low key word (depth bits), 1: the high word (tile)
    uint blocks;   // workgroups of 1024 keys
};

#define RADIX_BITS 4u
#define RADIX 16u
#define BLOCK 1024u
