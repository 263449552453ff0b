#version 450
// The (view, Gaussian) slots that emit a tile, packed in slot order for the depth sort:
// a slot with a count goes to its place among them (`visible_at`, the exclusive prefix sum
// of the projection's visibility flags), with its depth code as the key and itself as the
// value. Culled slots sort to nothing: on a street most of the submap is behind the camera
// (13% of revisit frame 1120's slots are in view), and sorting them all took most of a
// render. The packing keeps slot order, so the stable sort gives the same depth order of
// the slots that emit as a sort of all of them did.
#extension GL_GOOGLE_include_directive : require
#include "splat_types.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };   // P.pass_count = slots
layout(std430, binding = 0) readonly buffer Counts { uint counts[]; };
layout(std430, binding = 1) readonly buffer VisibleAt { uint visible_at[]; };
layout(std430, binding = 2) readonly buffer Codes { uint codes[]; };
layout(std430, binding = 3) writeonly buffer Keys { uint keys[]; };
layout(std430, binding = 4) writeonly buffer Values { uint values[]; };

void main() {
    uint slot = gl_GlobalInvocationID.x;
    if (slot < P.pass_count && counts[slot] > 0u) {
        uint at = visible_at[slot];
        keys[at] = codes[slot];
        values[at] = slot;
    }
}
