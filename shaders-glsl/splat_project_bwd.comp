#version 450
// The backward pass of the projection: from the gradients of each projected Gaussian (2D
// mean, conic, opacity, colour, depth) to its 14 parameters and to each view's pose twist
// [v; w] (T_cw <- exp(xi) T_cw). x: Gaussian, y: view. Mirrors project_backward in
// src/splat/cpu.rs.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_shader_atomic_float : require
#include "splat_types.glsl"
#include "splat_math.glsl"

layout(local_size_x = 256) in;
layout(push_constant) uniform Push { RenderParams P; };
layout(std430, binding = 0) readonly buffer Gaussians { Gaussian gaussians[]; };
layout(std430, binding = 1) readonly buffer Views { View views[]; };
layout(std430, binding = 2) readonly buffer Proj { Projected projected[]; };
layout(std430, binding = 3) readonly buffer ProjGrad { float proj_grad[]; };
layout(std430, binding = 4) buffer GaussGrad { float gauss_grad[]; };
layout(std430, binding = 5) buffer PoseGrad { float pose_grad[]; };
layout(std430, binding = 6) readonly buffer Counts { uint counts[]; };

shared float s_pose[6][256];

mat3 hat(vec3 v) {
    return mat3(0.0, v.z, -v.y, -v.z, 0.0, v.x, v.y, -v.x, 0.0);
}

float sum_product(mat3 a, mat3 b) {
    return dot(a[0], b[0]) + dot(a[1], b[1]) + dot(a[2], b[2]);
}

void main() {
    uint g = gl_GlobalInvocationID.x;
    uint v = gl_WorkGroupID.y;
    uint t = gl_LocalInvocationID.x;
    float pose[6] = float[6](0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    uint slot = v * P.gaussian_count + g;
    // A slot with no tile (culled, or in a block the projection skipped, whose projection
    // was not written) has no gradient.
    if (g < P.gaussian_count && counts[slot] > 0u) {
        Gaussian gs = gaussians[P.gaussian_base + g];
        Projected pr = projected[slot];
        uint gb = slot * PROJ_GRAD;
        vec2 g_mean = vec2(proj_grad[gb], proj_grad[gb + 1u]);
        vec3 g_conic = vec3(proj_grad[gb + 2u], proj_grad[gb + 3u], proj_grad[gb + 4u]);
        float g_opacity = proj_grad[gb + 5u];
        vec3 g_colour = vec3(proj_grad[gb + 6u], proj_grad[gb + 7u], proj_grad[gb + 8u]);
        float g_depth = proj_grad[gb + 9u];

        mat3 W = view_rotation(views[v]);
        vec3 m = vec3(gs.mean[0], gs.mean[1], gs.mean[2]);
        vec3 pc = W * m + view_translation(views[v]);
        vec3 s = exp(vec3(gs.log_scale[0], gs.log_scale[1], gs.log_scale[2]));
        vec4 q_raw = gaussian_quat(gs);
        float q_norm = max(length(q_raw), 1e-12);
        vec4 q = q_raw / q_norm;
        mat3 R = quat_to_mat(q);
        mat3 M = R * mat3(s.x, 0.0, 0.0, 0.0, s.y, 0.0, 0.0, 0.0, s.z);
        mat3 cov_cam = W * (M * transpose(M)) * transpose(W);
        float x = pc.x, y = pc.y, z = pc.z;
        float fx = P.fx, fy = P.fy;
        vec2 lim = fov_limits(P);
        vec3 cx3 = clamp_off_axis(x, z, lim.x);   // tx, dtx/dx, dtx/dz
        vec3 cy3 = clamp_off_axis(y, z, lim.y);
        float tx = cx3.x, ty = cy3.x;
        mat3x2 J = mat3x2(fx / z, 0.0, 0.0, fy / z, -fx * tx / (z * z), -fy * ty / (z * z));

        float o = pr.opacity;
        uint out_base = g * 14u;
        atomicAdd(gauss_grad[out_base + 13u], g_opacity * o * (1.0 - o));
        atomicAdd(gauss_grad[out_base + 10u], g_colour.r);
        atomicAdd(gauss_grad[out_base + 11u], g_colour.g);
        atomicAdd(gauss_grad[out_base + 12u], g_colour.b);

        vec3 cn = pr.conic_radius.xyz;
        mat2 Q = mat2(cn.x, cn.y, cn.y, cn.z);
        mat2 Gq = mat2(g_conic.x, 0.5 * g_conic.y, 0.5 * g_conic.y, g_conic.z);
        mat2 g_cov2d = -(Q * Gq * Q);
        mat3 g_cov_cam = transpose(J) * g_cov2d * J;
        mat3x2 g_j = 2.0 * g_cov2d * J * cov_cam;   // element (row r, column c) = g_j[c][r]

        vec3 g_p = vec3(0.0, 0.0, g_depth);
        g_p.x += g_j[2][0] * (-fx / (z * z)) * cx3.y + g_mean.x * fx / z;
        g_p.y += g_j[2][1] * (-fy / (z * z)) * cy3.y + g_mean.y * fy / z;
        g_p.z += g_j[0][0] * (-fx / (z * z)) + g_j[2][0] * (2.0 * fx * tx / (z * z * z) - fx * cx3.z / (z * z))
               + g_j[1][1] * (-fy / (z * z)) + g_j[2][1] * (2.0 * fy * ty / (z * z * z) - fy * cy3.z / (z * z));
        g_p.z += -g_mean.x * fx * x / (z * z) - g_mean.y * fy * y / (z * z);

        vec3 g_m = transpose(W) * g_p;
        atomicAdd(gauss_grad[out_base + 0u], g_m.x);
        atomicAdd(gauss_grad[out_base + 1u], g_m.y);
        atomicAdd(gauss_grad[out_base + 2u], g_m.z);
        vec3 g_rot_point = cross(pc, g_p);
        for (int k = 0; k < 3; k++) {
            vec3 e = vec3(0.0);
            e[k] = 1.0;
            pose[k] = g_p[k];
            pose[3 + k] = g_rot_point[k] + 2.0 * sum_product(g_cov_cam, hat(e) * cov_cam);
        }

        mat3 g_cov = transpose(W) * g_cov_cam * W;
        mat3 g_mm = 2.0 * g_cov * M;
        mat3 GR;
        for (int k = 0; k < 3; k++) {
            atomicAdd(gauss_grad[out_base + 3u + uint(k)], dot(g_mm[k], R[k]) * s[k]);
            GR[k] = g_mm[k] * s[k];
        }
        // GR(r, c) = GR[c][r]; the derivatives of R(q) by w, x, y, z.
        float qw = q.x, qx = q.y, qy = q.z, qz = q.w;
        vec4 g_qn;
        g_qn.x = GR[1][0] * (-2.0 * qz) + GR[2][0] * (2.0 * qy) + GR[0][1] * (2.0 * qz)
               + GR[2][1] * (-2.0 * qx) + GR[0][2] * (-2.0 * qy) + GR[1][2] * (2.0 * qx);
        g_qn.y = GR[1][0] * (2.0 * qy) + GR[2][0] * (2.0 * qz) + GR[0][1] * (2.0 * qy)
               + GR[1][1] * (-4.0 * qx) + GR[2][1] * (-2.0 * qw) + GR[0][2] * (2.0 * qz)
               + GR[1][2] * (2.0 * qw) + GR[2][2] * (-4.0 * qx);
        g_qn.z = GR[0][0] * (-4.0 * qy) + GR[1][0] * (2.0 * qx) + GR[2][0] * (2.0 * qw)
               + GR[0][1] * (2.0 * qx) + GR[2][1] * (2.0 * qz) + GR[0][2] * (-2.0 * qw)
               + GR[1][2] * (2.0 * qz) + GR[2][2] * (-4.0 * qy);
        g_qn.w = GR[0][0] * (-4.0 * qz) + GR[1][0] * (-2.0 * qw) + GR[2][0] * (2.0 * qx)
               + GR[0][1] * (2.0 * qw) + GR[1][1] * (-4.0 * qz) + GR[2][1] * (2.0 * qy)
               + GR[0][2] * (2.0 * qx) + GR[1][2] * (2.0 * qy);
        vec4 g_q = (g_qn - q * dot(q, g_qn)) / q_norm;
        for (int k = 0; k < 4; k++) {
            atomicAdd(gauss_grad[out_base + 6u + uint(k)], g_q[k]);
        }
    }
    // Sum the pose gradient over the workgroup, then one atomic per component.
    for (int k = 0; k < 6; k++) {
        s_pose[k][t] = pose[k];
    }
    barrier();
    for (uint stride = 128u; stride > 0u; stride >>= 1) {
        if (t < stride) {
            for (int k = 0; k < 6; k++) {
                s_pose[k][t] += s_pose[k][t + stride];
            }
        }
        barrier();
    }
    if (t == 0u) {
        for (int k = 0; k < 6; k++) {
            atomicAdd(pose_grad[v * 6u + uint(k)], s_pose[k][0]);
        }
    }
}
