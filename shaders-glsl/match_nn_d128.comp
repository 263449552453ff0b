#version 450
// Nearest neighbours of 128-float descriptors (see match_nn.glsl).
#define MATCH_QUADS 32u
// Rows of A an invocation holds: 128 vec4 registers, as in every variant (mirrors
// matching.rs's DIMS).
#define MATCH_ROWS 4u
#include "match_nn.glsl"
