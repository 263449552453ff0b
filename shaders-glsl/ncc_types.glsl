// Mirrors `NccParams` in src/loc/ncc.rs, field for field (#[repr(C)], 16 bytes).
struct NccParams {
    uint pixel_count;      // pixels in one image (width * height)
    uint candidate_count;  // images in the batch to score
    float min_variance;    // below this per-pixel variance an image counts as flat: score 0
    uint pad0;
};
