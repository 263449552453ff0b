#version 450
// The (view, Gaussian) slots that emit a tile, packed in slot order for the depth sort:
// a slot with a count goes to its place among them (`visible_at`, the exclusive prefix sum
// of the projection's visibility flags, which cover only the blocks it projected), with its
// depth code as the key and itself as the value. Culled slots sort to nothing: on a
// street most of the submap is behind the camera (13% of revisit frame 1120's slots are
// in view), and sorting them all took most of a render. The packing keeps slot order, so the stable sort gives the same depth order of
// the slots that emit as a sort of all of them did.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

#define BLOCK 256u
layout(local_size_x = BLOCK) in;
// P.pass_count = the flags: views x P.project_groups x BLOCK, in the projection's dispatch
// order.
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 1) readonly buffer VisibleAt { uint visible_at[]; };
layout(std430, binding = 2) readonly buffer Codes { uint codes[]; };
layout(std430, binding = 3) writeonly buffer Keys { uint keys[]; };
layout(std430, binding = 4) writeonly buffer Values { uint values[]; };
layout(std430, binding = 5) readonly buffer BlockList { uint block_list[]; };

void main() {
    // The flag's slot, as the projection placed it (splat_project.comp).
    uint d = gl_GlobalInvocationID.x;
    if (d >= P.pass_count) {
        return;
    }
    uint per_view = P.project_groups * BLOCK;
    uint v = d / per_view;
    uint i = (d % per_view) / BLOCK;
    uint list = v * P.block_stride;
    if (i >= block_list[list]) {
        return;
    }
    uint g = block_list[list + 1u + i] * BLOCK + d % BLOCK;
    uint slot = v * P.gaussian_count + g;
    if (g < P.gaussian_count && counts[slot] > 0u) {
        uint at = visible_at[d];
        keys[at] = codes[slot];
        values[at] = slot;
    }
}
