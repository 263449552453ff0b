// Mirrors `AdamParams` in src/train/adam.rs (64 bytes).
struct AdamParams {
    uint count;          // parameters in all (Gaussians x 14)
    uint pad0;
    float beta1;
    float beta2;
    float eps;
    float bias1;         // 1 - beta1^t
    float bias2;         // 1 - beta2^t
    float lr_mean;
    float lr_scale;
    float lr_rotation;
    float lr_colour;
    float lr_opacity;
    float pad1;
    float pad2;
    float pad3;
    float pad4;
};
