// Binning intersections by tile, in depth order, without sorting them: a counting sort in
// which each chunk of the depth order is one invocation's, walked serially. `bins` holds
// one counter per (tile, chunk), tile-major: bins[tile * bin_chunks + chunk]. Counted, then
// scanned (exclusive, in that order), each counter is where its chunk's first intersection
// with its tile goes; walking the chunk again in order and bumping the counter puts each
// tile's intersections chunk after chunk and, within a chunk, in depth order. Only
// invocation `chunk` touches column `chunk`, so there are no atomics, and the result equals
// a stable sort by tile of the intersections emitted in depth order.
//
// Chunks hold equal numbers of intersections, not of slots: the nearest Gaussians, first in
// depth order, are the largest on screen, and a chunk of them would hold many times the
// others' work (and could pass llvmpipe's 65535 loop iterations an invocation).
// A shader including this declares `offsets` (the exclusive prefix sum of the slots' tile
// counts in depth order) and sets P.pass_count = slots,
// P.bin_chunks and P.bin_kept (the intersections kept: the total, or the capacity).

// The first position i in depth order whose first intersection is at or after `isect`.
uint bin_first_slot(uint isect, uint slots) {
    uint lo = 0u;
    uint hi = slots;
    while (lo < hi) {
        uint mid = (lo + hi) / 2u;
        if (offsets[mid] < isect) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return lo;
}

// Chunk `chunk`'s positions in depth order, [first, end): those whose first intersection
// falls in its share of the kept intersections (the rest are past the capacity). The
// culled slots, last in depth order with nothing to emit, fall past every chunk.
uvec2 bin_chunk_range(RenderParams P, uint chunk) {
    uint kept = P.bin_kept;
    uint share = (kept + P.bin_chunks - 1u) / P.bin_chunks;
    uint first = bin_first_slot(min(chunk * share, kept), P.pass_count);
    uint end = bin_first_slot(min((chunk + 1u) * share, kept), P.pass_count);
    return uvec2(first, end);
}

// The global tile (view major) of tile (tx, ty) of view v.
uint bin_tile(RenderParams P, uint v, uint tx, uint ty) {
    return (v * P.tiles_y + ty) * P.tiles_x + tx;
}
