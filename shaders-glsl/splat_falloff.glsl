// A Gaussian's falloff exp(power) down one column of a tile, shared by the forward and
// backward rasterisers so that both see the same alpha to the last bit.
//
// power(dy) = -0.5 (a dx^2 + 2 b dx dy + c dy^2) is quadratic in the row, so from one row
// to the next it changes by step = -(b dx + c dy) - c/2, and the step by -c: the falloff
// is the previous row's times exp(step), and exp(step) the previous one's times exp(-c).
// Two exps start a chain and each row after costs two adds and two multiplies; an exp per
// pixel had taken a fifth of the forward pass at revisit frame 1000 on llvmpipe
// (docs/results.md). A chain spans
// FALLOFF_CHAIN rows and starts afresh after. The dilation keeps c <= 1 / DILATION, so a
// chain's first power is at most 40 below that of any of its rows whose alpha can reach
// ALPHA_MIN: what the threshold sees never comes from an exp that underflowed, and no ratio
// overflows. Against the CPU reference's exp(power) per pixel it differs by float rounding
// (tests/gpu_splat.rs).

#define FALLOFF_CHAIN 4u

struct Falloff {
    float power;
    float step;
    float falloff;
    float ratio;
};

// The chain's first row, dy below the Gaussian's centre, dx right of it.
Falloff falloff_start(vec3 conic, float dx, float dy) {
    Falloff f;
    f.power = -0.5 * (conic.x * dx * dx + 2.0 * conic.y * dx * dy + conic.z * dy * dy);
    f.step = -(conic.y * dx + conic.z * dy) - 0.5 * conic.z;
    f.falloff = exp(f.power);
    f.ratio = exp(f.step);
    return f;
}

// The next row's; `row_ratio` is exp(-c), the same for every row and column.
void falloff_next(inout Falloff f, float c, float row_ratio) {
    f.power += f.step;
    f.step -= c;
    f.falloff *= f.ratio;
    f.ratio *= row_ratio;
}
