// Binning intersections by tile, in depth order, without sorting them: a counting sort in
// which each chunk of the depth order is one invocation's, walked serially. `bins` holds
// one counter per (tile, chunk), tile-major: bins[tile * bin_chunks + chunk]. Counted, then
// scanned (exclusive, in that order), each counter is where its chunk's first intersection
// with its tile goes; walking the chunk again in order and bumping the counter puts each
// tile's intersections chunk after chunk and, within a chunk, in depth order. Only
// invocation `chunk` touches column `chunk`, so there are no atomics, and the result equals
// a stable sort by tile of the intersections emitted in depth order.
//
// Chunks hold equal shares of the intersections (of the boxes' tiles, in depth order,
// each slot's row-major from its top left), not of slots: the nearest Gaussians, first in
// depth order, are the largest on screen, and a chunk of them would hold many times the
// others' work. A slot can straddle two chunks; each walks its part, and as the chunks are
// in depth order a tile still gets its intersections in depth order. Equal shares also
// bound a chunk's loop iterations, which llvmpipe caps (gpu.rs, `bin_chunks`).
// A shader including this declares `offsets` (the exclusive prefix sum of the slots' tile
// counts in depth order) and sets P.pass_count = slots,
// P.bin_chunks and P.bin_kept (the intersections kept: the total, or the capacity).

// The position in depth order of the slot that holds intersection `isect`: the last one
// whose first intersection is at or before it (every slot here has at least one).
uint bin_slot_at(uint isect, uint slots) {
    uint lo = 0u;
    uint hi = slots;
    while (lo < hi) {
        uint mid = (lo + hi) / 2u;
        if (offsets[mid] <= isect) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return max(lo, 1u) - 1u;
}

// Chunk `chunk`'s intersections, [first, end), of the kept ones (the rest are past the
// capacity).
uvec2 bin_chunk_range(RenderParams P, uint chunk) {
    uint kept = P.bin_kept;
    uint share = (kept + P.bin_chunks - 1u) / P.bin_chunks;
    uint first = min(chunk * share, kept);
    return uvec2(first, min(first + share, kept));
}

// Where a Gaussian reaches alpha >= ALPHA_MIN: d^T Q d <= s^2, s^2 = 2 ln(255 opacity), with
// what each of its rows needs, found once per Gaussian.
struct BinEllipse {
    vec2 mean;
    vec3 conic;       // Q: a, b, c
    float a_s2;       // a s^2
    float det;        // det Q
    float reach;      // half its height (plus the margin)
    float extreme;    // dy of its rightmost point (the leftmost is at -extreme)
};

// A margin of BIN_MARGIN px keeps the raster's own test the judge at the edge.
#define BIN_MARGIN 0.01

BinEllipse bin_ellipse(vec2 mean, vec3 conic, float opacity) {
    BinEllipse e;
    float s2 = max(2.0 * log(opacity / ALPHA_MIN), 0.0);
    float det = conic.x * conic.z - conic.y * conic.y;
    // The covariance Q^-1 is [[c, -b], [-b, a]] / det.
    float s = sqrt(s2);
    e.mean = mean;
    e.conic = conic;
    e.a_s2 = conic.x * s2;
    e.det = det;
    e.reach = s * sqrt(conic.x / det) + BIN_MARGIN;
    e.extreme = -s * conic.y / sqrt(conic.z * det);
    return e;
}

// The tiles [x0, x1) of tile row `ty` that the ellipse reaches at some pixel centre, within
// its box: where it meets the row's band of pixel-centre heights. Its right edge is concave
// in dy, its left edge convex, so over the band each is extreme where the ellipse's own
// rightmost or leftmost point is, clamped into the band. 8x8 tiles of a street map's
// Gaussians: 72% of their boxes' tiles.
uvec2 bin_row_span(BinEllipse e, uvec4 box, uint ty) {
    float top = float(ty * TILE) + 0.5 - e.mean.y;
    float lo = max(top, -e.reach);
    float hi = min(top + float(TILE - 1u), e.reach);
    if (lo > hi) {
        return uvec2(box.x, box.x);
    }
    float dy_right = clamp(e.extreme, lo, hi);
    float dy_left = clamp(-e.extreme, lo, hi);
    float half_right = sqrt(max(e.a_s2 - e.det * dy_right * dy_right, 0.0));
    float half_left = sqrt(max(e.a_s2 - e.det * dy_left * dy_left, 0.0));
    float right = e.mean.x + (half_right - e.conic.y * dy_right) / e.conic.x + BIN_MARGIN;
    float left = e.mean.x - (half_left + e.conic.y * dy_left) / e.conic.x - BIN_MARGIN;
    // Tile tx holds the pixel centres tx TILE + 0.5 .. tx TILE + TILE - 0.5.
    float t = float(TILE);
    float x0 = clamp(ceil((left - (t - 0.5)) / t), float(box.x), float(box.y));
    float x1 = clamp(floor((right - 0.5) / t) + 1.0, float(box.x), float(box.y));
    return uvec2(uint(x0), uint(max(x0, x1)));
}

// The global tile (view major) of tile (tx, ty) of view v.
uint bin_tile(RenderParams P, uint v, uint tx, uint ty) {
    return (v * P.tiles_y + ty) * P.tiles_x + tx;
}
