// The projection shared by the forward and backward kernels (see src/splat/cpu.rs, the
// specification).

mat3 quat_to_mat(vec4 q) {
    float w = q.x, x = q.y, y = q.z, z = q.w;
    // Column-major: columns are written out.
    return mat3(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y),
        2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x),
        2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y));
}

mat3 view_rotation(View view) {
    // Rows are stored; GLSL matrices are column-major.
    return transpose(mat3(view.row0.xyz, view.row1.xyz, view.row2.xyz));
}

vec3 view_translation(View view) {
    return vec3(view.row0.w, view.row1.w, view.row2.w);
}

vec4 gaussian_quat(Gaussian gs) {
    return vec4(gs.rotation[0], gs.rotation[1], gs.rotation[2], gs.rotation[3]);
}

// t = clamp(x / z, -lim, lim) z, with dt/dx and dt/dz (see clamp_off_axis in cpu.rs).
vec3 clamp_off_axis(float x, float z, float lim) {
    float r = x / z;
    if (r > lim) {
        return vec3(lim * z, 0.0, lim);
    }
    if (r < -lim) {
        return vec3(-lim * z, 0.0, -lim);
    }
    return vec3(x, 1.0, 0.0);
}

vec2 fov_limits(RenderParams P) {
    return JACOBIAN_FOV_LIMIT * 0.5 * vec2(float(P.width) / P.fx, float(P.height) / P.fy);
}

// Returns false when the Gaussian is culled (and p.conic_radius.w = 0).
bool project_gaussian(Gaussian gs, View view, RenderParams P, out Projected p) {
    p.mean2d = vec2(0.0);
    p.depth = 0.0;
    p.opacity = 0.0;
    p.conic_radius = vec4(0.0);
    p.colour = vec4(gs.colour[0], gs.colour[1], gs.colour[2], 0.0);
    p.tiles = uvec4(0u);
    mat3 W = view_rotation(view);
    vec3 m = vec3(gs.mean[0], gs.mean[1], gs.mean[2]);
    vec3 pc = W * m + view_translation(view);
    if (pc.z < NEAR || pc.z >= P.max_depth) {
        return false;
    }
    float opacity = 1.0 / (1.0 + exp(-gs.opacity_logit));
    if (opacity * 255.0 <= 1.0) {
        return false;
    }
    vec3 s = exp(vec3(gs.log_scale[0], gs.log_scale[1], gs.log_scale[2]));
    vec4 q = gaussian_quat(gs);
    q /= max(length(q), 1e-12);
    mat3 R = quat_to_mat(q);
    mat3 M = R * mat3(s.x, 0.0, 0.0, 0.0, s.y, 0.0, 0.0, 0.0, s.z);
    mat3 cov_cam = W * (M * transpose(M)) * transpose(W);
    float z = pc.z;
    // J as a 3x2 (column-major: 3 columns of 2 rows).
    vec2 lim = fov_limits(P);
    float tx = clamp_off_axis(pc.x, z, lim.x).x;
    float ty = clamp_off_axis(pc.y, z, lim.y).x;
    mat3x2 J = mat3x2(P.fx / z, 0.0, 0.0, P.fy / z, -P.fx * tx / (z * z), -P.fy * ty / (z * z));
    mat2 cov2d = J * cov_cam * transpose(J) + mat2(DILATION, 0.0, 0.0, DILATION);
    float a = cov2d[0][0], b = cov2d[1][0], c = cov2d[1][1];
    float det = a * c - b * b;
    if (det <= 0.0) {
        return false;
    }
    vec3 conic = vec3(c / det, -b / det, a / det);
    float mid = 0.5 * (a + c);
    float lambda = mid + sqrt(max(mid * mid - det, 0.1));
    float sigmas = sqrt(2.0 * log(255.0 * opacity));
    float radius = ceil(sigmas * sqrt(lambda));
    // The tiles are those of the ellipse's bounding box, not of the circle of its long axis: a
    // disc of road seen at a grazing angle is wide and flat, and the circle put it in tiles
    // far above and below where it draws.
    vec2 extent = ceil(sigmas * sqrt(vec2(a, c)));
    vec2 mean2d = vec2(P.fx * pc.x / z + P.cx, P.fy * pc.y / z + P.cy);
    float t = float(TILE);
    uvec4 tiles = uvec4(
        uint(clamp(floor((mean2d.x - extent.x) / t), 0.0, float(P.tiles_x))),
        uint(clamp(ceil((mean2d.x + extent.x) / t), 0.0, float(P.tiles_x))),
        uint(clamp(floor((mean2d.y - extent.y) / t), 0.0, float(P.tiles_y))),
        uint(clamp(ceil((mean2d.y + extent.y) / t), 0.0, float(P.tiles_y))));
    if (tiles.x >= tiles.y || tiles.z >= tiles.w) {
        return false;
    }
    p.mean2d = mean2d;
    p.depth = z;
    p.opacity = opacity;
    p.conic_radius = vec4(conic, radius);
    p.tiles = tiles;
    return true;
}

// The radix sort's 16-bit depth code: log-spaced from NEAR to DEPTH_CODE_FAR, steps of
// 1.7e-4 relative (fine enough for front-to-back order, and half the sort passes of the
// float's 32 bits).
uint depth_code(float depth) {
    float code = log(depth / NEAR) / log(DEPTH_CODE_FAR / NEAR);
    return uint(clamp(code, 0.0, 1.0) * 65535.0 + 0.5);
}
