// Shared structs of the splatting kernels. Each mirrors a #[repr(C)] type in src/splat/gpu.rs
// field for field; the sizes are checked there.

// `Gaussian` in src/splat/gaussian.rs: 14 floats, 56 bytes.
struct Gaussian {
    float mean[3];
    float log_scale[3];
    float rotation[4];   // w, x, y, z; not necessarily normalised
    float colour[3];
    float opacity_logit;
};

// `GpuView`: world-to-camera of one view, rows of R with t in w. 48 bytes.
struct View {
    vec4 row0;
    vec4 row1;
    vec4 row2;
};

// `GpuProjected`: one Gaussian in one view on the image plane. 64 bytes.
struct Projected {
    vec2 mean2d;
    float depth;
    float opacity;
    vec4 conic_radius;   // a, b, c (inverse 2D covariance [[a, b], [b, c]]), radius; radius 0 = culled
    vec4 colour;         // rgb, unused
    uvec4 tiles;         // x0, x1, y0, y1: tiles [x0, x1) x [y0, y1)
};

// `RenderParams`: push constants of every splatting kernel. 80 bytes.
struct RenderParams {
    uint gaussian_count;
    uint view_count;
    uint width;
    uint height;
    uint tiles_x;
    uint tiles_y;
    uint intersection_capacity;
    uint pass_count;       // kernel-specific count (scan length, intersections, ...)
    float fx;
    float fy;
    float cx;
    float cy;
    float max_depth;       // Gaussians at or beyond this depth are dropped (overflow)
    uint gaussian_base;    // the first Gaussian of the half rendered (double-buffered submaps)
    uint bin_chunks;       // the binning's chunks of the depth order (splat_bin.glsl)
    uint bin_kept;         // the intersections binned (at most intersection_capacity)
    uint bin_pass;         // splat_bin_walk.comp: 0 counts, 1 places
    uint block_stride;     // splat_project.comp: words per view in its list of blocks
    uint project_groups;   // splat_compact.comp: the projection's workgroups per view
    uint pad2;
};

// Tiles of 8x8 pixels (mirrors TILE in src/splat/cpu.rs): most Gaussians of a street map are
// a few pixels across at training size, and most pixels of a 16x16 tile evaluated each one
// for nothing (training ran 1.7 times faster with 8x8, the same images to 4 digits of PSNR).
// A raster workgroup is one tile, and fetches its list a tile's worth at a time.
#define TILE_SIDE 8
#define TILE uint(TILE_SIDE)
#define TILE_PIXELS (TILE * TILE)
#define NEAR 0.2
// A tile blends at most this many of its nearest intersections (mirrors MAX_TILE_ENTRIES in
// src/splat/cpu.rs). A fixed budget per tile, and within llvmpipe's limit: it stops every
// invocation after 65535 loop iterations, all loops of the shader counted together.
#define MAX_TILE_ENTRIES 60000u
// Depths past this share the last sort code (metres).
#define DEPTH_CODE_FAR 10000.0
#define ALPHA_MIN (1.0 / 255.0)
#define ALPHA_MAX 0.99
#define T_MIN 1e-4
#define DILATION 0.3
// A prefix sum's block: the values one workgroup of scan_reduce/scan_down covers (mirrors
// SCAN_BLOCK in src/splat/gpu.rs), and its invocations (on llvmpipe one 8-lane vector).
#define SCAN_BLOCK 1024u
#define SCAN_LANES 8u
// The Jacobian's off-axis clamp, in half fields of view (JACOBIAN_FOV_LIMIT in cpu.rs).
#define JACOBIAN_FOV_LIMIT 1.3
// Per-(view, Gaussian) gradients of the projected quantities, in floats.
#define PROJ_GRAD 10u
